"""Weight-space blending of a finetune with its base (WiSE-FT, Wortsman et al. 2022):
`blend_checkpoints(base, tuned, share, out)` writes a `pretrained_model` dir whose every weight
is `(1 - share) * base + share * tuned` (a fraction: 0 = the base, 1 = the finetune).

It is the measured answer to "finetuning on a task the starter already does costs it layouts"
(benchmarks/README.md, "Learning, twenty-third session"), and part of the few-shot recipe
(`policy.train.recipe.FEW_SHOT.blend`): at share 0.75 the `pick_place` finetune of 10 new demos
scored 40/50 held-out layouts (the finetune alone 31, the starter 40) and the `stack` one 25/50
(18, 28), with no training, while on a place the starter was never shown it kept the gain
(`zone(red)` 23/50 and 33/50 against the finetunes' 23 and 35; share 0.5: 12 and 7).

A run that already is a blend (the few-shot recipe writes one, `OUT/blended`) is re-blended
from its finetune: the share is always of the finetune's weights.

A blend is only meaningful between two checkpoints of one architecture that read state and
unnormalise actions with the same statistics (a finetune from the starter keeps the starter's:
`policy.train.norm`); anything else is refused with `CheckpointMismatch`. The output takes the
finetune's config, processors and card (its async and sampling settings), the card naming the
blend.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Final

import numpy as np
from safetensors.torch import load_file, save_file

from policy.features import ACTION, STATE
from policy.smolvla.checkpoint import (
    CARD,
    CheckpointError,
    CheckpointMismatch,
    read_card,
    resolve_checkpoint,
)
from policy.train.norm import processor_stats

WEIGHTS: Final = "model.safetensors"


def check_share(share: float) -> float:
    """`share` when it is a finite fraction in [0, 1], else `ValueError` saying so."""
    if not (isinstance(share, int | float) and math.isfinite(share) and 0.0 <= share <= 1.0):
        raise ValueError(f"share must be in [0, 1] (0 = the base, 1 = the finetune), got {share}")
    return float(share)


def finetune_of(ckpt: Path) -> Path:
    """The finetune a blend was made of (its card's `blend.tuned`), `ckpt` itself for anything
    else: blending a blend again re-blends its finetune, so a share is always the finetune's."""
    source = read_card(ckpt).get("blend", {})
    tuned = source.get("tuned") if isinstance(source, dict) else None
    if tuned is None:
        return ckpt
    if not Path(tuned).is_dir():
        raise CheckpointError(f"{ckpt} is a blend of {tuned}, which is gone")
    return resolve_checkpoint(tuned)


def _same_stats(base: Path, tuned: Path) -> None:
    for key, which in ((STATE, "preprocessor"), (ACTION, "postprocessor")):
        a, b = processor_stats(base, which), processor_stats(tuned, which)
        for stat in ("mean", "std"):
            name = f"{key}.{stat}"
            if name not in a or name not in b:
                raise CheckpointMismatch(
                    f"no {name} in the {which} of {base if name not in a else tuned}"
                )
            if a[name].shape != b[name].shape or not np.allclose(a[name], b[name], rtol=1e-5):
                raise CheckpointMismatch(
                    f"{tuned} normalises {key} with other stats than {base} ({name}); a blend "
                    "would mix two unit systems (finetune it with the base's stats, the default "
                    "for a checkpoint base)"
                )


def blend_checkpoints(base: str | Path, tuned: str | Path, share: float, out: str | Path) -> Path:
    """Write the blend of `base` and `tuned` (checkpoint or run dirs) at `share` into the new
    dir `out` and return it; `CheckpointError` / `CheckpointMismatch` / `ValueError` say what
    is wrong, before anything is written."""
    share = check_share(share)
    base_dir, tuned_dir = resolve_checkpoint(base), finetune_of(resolve_checkpoint(tuned))
    out = Path(out)
    if out.exists():
        raise CheckpointError(f"{out} already exists; name a new directory")
    try:
        a, b = load_file(str(base_dir / WEIGHTS)), load_file(str(tuned_dir / WEIGHTS))
    except Exception as e:  # safetensors raises its own error types on a damaged file
        raise CheckpointError(f"cannot read the weights: {type(e).__name__}: {e}") from e
    if set(a) != set(b):
        extra = sorted(set(a) ^ set(b))[:3]
        raise CheckpointMismatch(f"{base_dir} and {tuned_dir} hold different weights ({extra})")
    for k in a:
        if a[k].shape != b[k].shape or not a[k].is_floating_point():
            raise CheckpointMismatch(
                f"weight {k}: {tuple(a[k].shape)} {a[k].dtype} in the base, "
                f"{tuple(b[k].shape)} {b[k].dtype} in the finetune"
            )
    try:
        _same_stats(base_dir, tuned_dir)
    except (OSError, UnicodeDecodeError, ValueError, KeyError) as e:
        if isinstance(e, CheckpointMismatch):
            raise
        raise CheckpointError(f"cannot read the processors' stats: {type(e).__name__}: {e}") from e
    mixed = {k: ((1.0 - share) * a[k] + share * b[k]).to(a[k].dtype).contiguous() for k in a}
    card = read_card(tuned_dir)  # a broken card is refused before anything is written
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(tuned_dir, tmp)
    save_file(mixed, str(tmp / WEIGHTS))
    what = f"{share:g} of {tuned_dir} blended with {1 - share:g} of {base_dir}"
    card = {
        **card,
        "what": what,
        "blend": {"base": str(base_dir), "tuned": str(tuned_dir), "share": share},
    }
    card.pop("held_out", None)  # the finetune's or the base's scores are not the blend's
    (tmp / CARD).write_text(json.dumps(card, indent=2) + "\n")
    tmp.rename(out)
    return out


__all__ = ["WEIGHTS", "blend_checkpoints", "check_share", "finetune_of"]
