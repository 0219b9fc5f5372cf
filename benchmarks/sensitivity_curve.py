"""Does a policy learn to look at the scene while it trains? `diagnose --task` on each checkpoint
of a run, on training and held-out layouts: the first chunk's spread across layouts over the
scripted expert's (pan, lift, elbow) against training steps.

Each point is `smolvla-playground diagnose --policy CKPT --task TASK --layouts N --seed S
--inference stock --json`, cached as `--cache/sens_<run>_<step>_<seed>.json`. Prints a table
and writes `results/<name>.png`.

    .venv/bin/python benchmarks/sensitivity_curve.py --run benchmarks/out/pretrained/run \
        --steps 1000 3000 6000 --name sensitivity_pretrained
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CLI = [sys.executable, "-m", "app.cli.main"]
JOINTS = ("shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos")


def sensitivity(ckpt: Path, task: str, seed: int, layouts: int, cache: Path) -> dict:
    if not cache.is_file():
        cmd = [*CLI, "diagnose", "--policy", str(ckpt), "--task", task, "--layouts",
               str(layouts), "--seed", str(seed), "--inference", "stock", "--json"]  # fmt: skip
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(out.strip().splitlines()[-1])
    return json.loads(cache.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a finetune --out directory")
    ap.add_argument("--steps", type=int, nargs="+", required=True)
    ap.add_argument("--task", default="pick_place(red)")
    ap.add_argument("--train-seed", type=int, default=0, help="first training layout")
    ap.add_argument("--held-out-seed", type=int, default=5000)
    ap.add_argument("--layouts", type=int, default=12)
    ap.add_argument("--cache", type=Path, default=RESULTS / "sensitivity")
    ap.add_argument("--name", default="sensitivity")
    args = ap.parse_args()
    tag = args.run.parent.name or args.run.name
    rows = []
    for step in args.steps:
        ckpt = args.run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        for seed, split in ((args.train_seed, "training"), (args.held_out_seed, "held-out")):
            cache = args.cache / f"sens_{tag}_{step:06d}_{seed}.json"
            d = sensitivity(ckpt, args.task, seed, args.layouts, cache)
            rows.append({"step": step, "split": split, **{j: d["spread"][j] for j in JOINTS}})
    print("| step | layouts | pan / lift / elbow spread vs the expert |\n|---|---|---|")
    for r in rows:
        print(f"| {r['step']} | {r['split']} | " + " / ".join(f"{r[j]:.2f}" for j in JOINTS) + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for split, style in (("training", "o-"), ("held-out", "s--")):
        pts = [r for r in rows if r["split"] == split]
        mean = [sum(r[j] for j in JOINTS) / len(JOINTS) for r in pts]
        ax.plot([r["step"] for r in pts], mean, style, label=f"{split} layouts")
    ax.axhline(1.0, color="grey", lw=1, ls=":", label="scripted expert")
    ax.set_xlabel("training step")
    ax.set_ylabel("first-chunk spread across layouts / expert's")
    ax.set_ylim(0, 1.1)
    ax.set_title(
        f"does the policy look at the cubes? {args.task}, {args.layouts} layouts", fontsize=10
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / f"{args.name}.png", dpi=100)
    (RESULTS / f"{args.name}.json").write_text(
        json.dumps(
            {"args": vars(args) | {"run": str(args.run), "cache": str(args.cache)}, "rows": rows},
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
