"""The `lerobot-train` arguments for a finetune base, and the post-training stats check.

`tiny` trains SmolVLA from scratch on the locally built tiny SmolVLM (`--policy.type=smolvla
--policy.vlm_model_name=DIR --policy.load_vlm_weights=false` plus the tiny shapes of
`policy.smolvla.offline`) and the recipe's settings (`policy.train.recipe`); a checkpoint PATH
or a Hub id uses `--policy.path` and keeps the settings it was trained with.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Final

import numpy as np

from policy.features import ACTION, STATE
from policy.smolvla.checkpoint import CheckpointMismatch, is_hub_id, read_config, resolve_checkpoint
from policy.smolvla.offline import POLICY_SETTINGS, SIZES, build_smolvlm_dir
from policy.train.norm import processor_stats
from policy.train.recipe import recipe_for

#: Bases `finetune` trains from scratch (random weights on a locally built SmolVLM).
SCRATCH_BASES: Final = ("tiny", "small")


def base_args(policy: str, device: str, cache_dir: Path | None) -> list[str]:
    """`--policy.*` arguments for the base `policy` (`tiny` | `small` | `starter` | PATH |
    HUB_ID)."""
    common = ["--policy.push_to_hub=false", f"--policy.device={device}"]
    if policy in SCRATCH_BASES:
        vlm = build_smolvlm_dir(policy, cache_dir)
        res = SIZES[policy].image_size
        settings = [f"--policy.{k}={v}" for k, v in POLICY_SETTINGS[policy].items()]
        return [
            "--policy.type=smolvla",
            f"--policy.vlm_model_name={vlm}",
            "--policy.load_vlm_weights=false",
            f"--policy.resize_imgs_with_padding=[{res},{res}]",
            *settings,
            *recipe_for(policy).policy_args(),  # from scratch: its recipe (policy.train.recipe)
            *common,
        ]
    if is_hub_id(policy):
        return [f"--policy.path={policy}", *common]
    ckpt = base_checkpoint(policy, cache_dir)
    from policy.smolvla.backend import ensure_vlm_dir

    # a clear error for a malformed config before the trainer starts
    ensure_vlm_dir(str(read_config(ckpt).get("vlm_model_name", "")))
    return [f"--policy.path={ckpt}", *common]


def base_checkpoint(policy: str, cache_dir: Path | None) -> Path:
    """The local `pretrained_model` dir of a checkpoint base: `starter` (the shipped starter,
    `policy.smolvla.starter`) or a PATH."""
    if policy == "starter":
        from policy.smolvla.starter import starter_checkpoint

        return starter_checkpoint(cache_dir)
    return resolve_checkpoint(policy)


def check_trained_stats(ckpt: Path, dataset_root: Path) -> None:
    """The checkpoint normalizes state and action with the dataset's mean/std (lerobot#1763
    made this silently false once; the snapshot's, which hold the base's under
    `policy.train.norm`); `CheckpointMismatch` if not."""
    ds = json.loads((dataset_root / "meta" / "stats.json").read_text())
    pre = processor_stats(ckpt, "preprocessor")
    post = processor_stats(ckpt, "postprocessor")
    for key, stats in ((STATE, pre), (ACTION, post)):
        for stat in ("mean", "std"):
            got = stats.get(f"{key}.{stat}")
            want = np.asarray(ds[key][stat], np.float32)
            if got is None or not np.allclose(got, want, rtol=1e-4, atol=1e-4):
                raise CheckpointMismatch(
                    f"{ckpt}: the {key} {stat} it normalizes with ({got}) is not the dataset's "
                    f"({want}); the policy would see unnormalized joints"
                )


__all__ = ["SCRATCH_BASES", "base_args", "base_checkpoint", "check_trained_stats"]
