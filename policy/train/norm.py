"""Which normalisation a finetune trains with: the base's, or the new demos'.

lerobot 0.6.1's trainer normalises `observation.state` and `action` with the training dataset's
`meta/stats.json`, also when it finetunes a checkpoint (the lerobot#1763 fix: right for a base
pretrained on other robots, like `lerobot/smolvla_base`). A base trained here on the same arm,
in the same units (SO-100: 5 x [deg], gripper [0..100]), already has stats from hundreds of
demos; ten new demos give another estimate (on 10 `pick_place` demos the pan's mean moves by
0.44 of the starter's std, the wrist roll's std shrinks to 0.69 of it), and every input and
output of the pretrained network moves with it. The starter with no training at all, only its
stats swapped for those demos' (`benchmarks/norm_swap.py`), scored 23/50 held-out layouts
against its own 40/50, and 10/50 against 28/50 on `stack` (benchmarks/README.md, "twentieth
session").

`use_base_stats(ckpt, root)` writes the base's state and action stats into a finetune's own
dataset snapshot (`<out>.dataset`, never the user's dataset) before `lerobot-train` reads it,
so the trainer's override puts back the stats the base already has. It records what it replaced
in `meta/stats_source.json` beside them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Final, Literal

import numpy as np
from safetensors.numpy import load_file

from policy.features import ACTION, STATE
from policy.smolvla.checkpoint import CheckpointMismatch

#: `base`: keep the checkpoint's stats; `demos`: lerobot's default, the dataset's.
NormStats = Literal["base", "demos"]
NORM_STATS: Final = ("base", "demos")
SOURCE_FILE: Final = "stats_source.json"


class StatsMismatch(CheckpointMismatch):
    """The base's stats cannot stand in for the dataset's (missing, or another shape)."""


def processor_stats(ckpt: Path, which: str) -> dict[str, np.ndarray]:
    """Every tensor the checkpoint's `policy_<which>.json` processor steps saved (the
    normaliser's `<feature>.<stat>` arrays), by key."""
    spec = json.loads((ckpt / f"policy_{which}.json").read_text())
    out: dict[str, np.ndarray] = {}
    for step in spec.get("steps", []):
        if "state_file" in step:
            out.update(load_file(str(ckpt / step["state_file"])))
    return out


def base_stats(ckpt: Path) -> dict[str, dict[str, list[float]]]:
    """The state stats the base normalises with (its preprocessor) and the action stats it
    unnormalises with (its postprocessor), as `meta/stats.json` entries."""
    out: dict[str, dict[str, list[float]]] = {}
    for key, which in ((STATE, "preprocessor"), (ACTION, "postprocessor")):
        tensors = processor_stats(ckpt, which)
        prefix = key + "."
        entry = {k[len(prefix) :]: v.tolist() for k, v in tensors.items() if k.startswith(prefix)}
        if "mean" not in entry or "std" not in entry:
            raise StatsMismatch(f"{ckpt}: its {which} has no {key} mean/std to keep")
        out[key] = entry
    return out


def use_base_stats(ckpt: Path, root: Path) -> None:
    """Replace the state and action entries of `root/meta/stats.json` (a finetune's snapshot)
    with the base checkpoint's; `StatsMismatch` when a shape differs."""
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    kept = base_stats(ckpt)
    for key, entry in kept.items():
        old = stats.get(key, {})
        if np.shape(old.get("mean")) != np.shape(entry["mean"]):
            raise StatsMismatch(
                f"the base's {key} has shape {np.shape(entry['mean'])}, the demos' "
                f"{np.shape(old.get('mean'))}"
            )
    source = {"stats": "base", "base": str(ckpt), "replaced": {k: stats.get(k) for k in kept}}
    (root / "meta" / SOURCE_FILE).write_text(json.dumps(source, indent=1))
    stats.update(kept)
    path.write_text(json.dumps(stats, indent=4))


__all__ = [
    "NORM_STATS",
    "NormStats",
    "StatsMismatch",
    "base_stats",
    "processor_stats",
    "use_base_stats",
]
