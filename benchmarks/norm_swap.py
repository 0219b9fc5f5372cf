"""The shipped starter with its normalisation swapped for a dataset's, and nothing else: where a
finetune from it starts under lerobot-train's default (`finetune --norm-stats demos`), before
one optimizer step.

lerobot normalises state and action with the training dataset's `meta/stats.json`, also from
a checkpoint; ten new demos give another mean and std (SO-100 units: 5 x [deg], gripper
[0..100]). This writes the starter's checkpoint with the dataset's state and action stats in
its pre- and postprocessor (weights, config and card unchanged) to `--out`, and prints how far
each joint's mean moved, in the starter's std. Score it beside the starter with
`policy_table.py` (same held-out layouts, paired by layout):

    .venv/bin/python benchmarks/norm_swap.py --dataset DEMOS --out /tmp/starter_demo_stats
    .venv/bin/python benchmarks/policy_table.py --policy starter=starter \\
        --policy demo_stats=/tmp/starter_demo_stats --baseline starter --sets h50 \\
        --cores 0 1 --name norm_swap_pick_place
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # policy

from policy.features import ACTION, FEATURE_NAMES, STATE  # noqa: E402
from policy.train.args import base_checkpoint  # noqa: E402
from policy.train.norm import base_stats  # noqa: E402


def swap_stats(ckpt: Path, dataset: Path, out: Path) -> None:
    """Copy `ckpt` to `out` with every state/action stat its processors saved replaced by
    `dataset`'s (`meta/stats.json`)."""
    stats = json.loads((dataset / "meta" / "stats.json").read_text())
    if out.exists():
        raise SystemExit(f"{out} exists")
    shutil.copytree(ckpt, out)
    for which in ("preprocessor", "postprocessor"):
        spec = json.loads((out / f"policy_{which}.json").read_text())
        for step in spec.get("steps", []):
            if "state_file" not in step:
                continue
            path = out / step["state_file"]
            tensors = load_file(str(path))
            for name, value in tensors.items():
                key, _, stat = name.rpartition(".")
                if key in (STATE, ACTION) and stat in stats[key]:
                    new = np.asarray(stats[key][stat], value.dtype).reshape(value.shape)
                    tensors[name] = new
            save_file(tensors, str(path))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, help="a recorded (or merged) dataset")
    ap.add_argument("--out", type=Path, required=True, help="the new checkpoint dir")
    ap.add_argument("--base", default="starter", help="the checkpoint to copy (default starter)")
    args = ap.parse_args()
    ckpt = base_checkpoint(args.base, None)
    swap_stats(ckpt, args.dataset, args.out)
    before, after = base_stats(ckpt), base_stats(args.out)
    print(f"{'joint':>18} {'key':>18} {'mean moved [std]':>17} {'std ratio':>10}")
    for key in (STATE, ACTION):
        mean0, std0 = np.asarray(before[key]["mean"]), np.asarray(before[key]["std"])
        mean1, std1 = np.asarray(after[key]["mean"]), np.asarray(after[key]["std"])
        for j, joint in enumerate(FEATURE_NAMES):
            moved = (mean1[j] - mean0[j]) / std0[j]
            print(f"{joint:>18} {key:>18} {moved:>+17.2f} {std1[j] / std0[j]:>10.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
