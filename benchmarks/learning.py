"""Success in the sim against CPU training time: the few-shot loop as a user runs it.

For each `--demos` count: the expert writes that many demonstrations of `--task` (seeds 0..n-1),
`finetune` trains the `--base` with the recipe's settings (`policy.train.recipe`), saving a
checkpoint every `--save-every` steps, and `eval` scores every checkpoint on the training
layouts (seed 0..) and on held-out layouts (`--held-out-seed`..), step-locked in sim time and
synchronous, on lerobot's stock inference path. Every figure comes from a CLI run in a
subprocess, as a user would type it. Prints a table, writes `benchmarks/results/learning.json`
and `learning.png` (success against training minutes).

Training minutes are wall time on this machine (2 shared cores: compare runs of one session).

    .venv/bin/python benchmarks/learning.py --task pick_place --demos 1 10 --steps 2000 \\
        --save-every 500 --train-seeds 1 --held-out 10
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CLI = [sys.executable, "-m", "app.cli.main"]


def run(cmd: list[str], log: Path) -> str:
    """Run a CLI command, its output appended to `log`; the last stdout line is returned."""
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=f, text=True)
        f.write(proc.stdout)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return proc.stdout.strip().splitlines()[-1]


def evaluate(ckpt: Path, task: str, seed: int, episodes: int, log: Path) -> dict:
    out = run(
        [
            *CLI,
            "eval",
            "--policy",
            str(ckpt),
            "--task",
            task,
            "--episodes",
            str(episodes),
            "--seed",
            str(seed),
            "--threshold",
            "0",
            "--inference",
            "stock",
            "--json",
        ],
        log,
    )
    return json.loads(out)  # fmt: skip


def one_run(args: argparse.Namespace, n: int, work: Path) -> list[dict]:
    log = work / f"demos{n}.log"
    data, out = work / f"data_{n}", work / f"run_{n}"
    if not data.exists():
        run([*CLI, "demos", "--task", args.task, "--episodes", str(n), "--seed", "0",
             "--out", str(data), "--json"], log)  # fmt: skip
    t0 = time.monotonic()
    if not out.exists():
        run([*CLI, "finetune", "--dataset", str(data), "--policy", args.base, "--steps",
             str(args.steps), "--batch-size", str(args.batch_size), "--save-freq",
             str(args.save_every), "--out", str(out), "--device", "cpu"], log)  # fmt: skip
    train_s = time.monotonic() - t0
    rows = []
    ckpts = sorted((out / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    for ck in ckpts:
        step = int(ck.name)
        model = ck / "pretrained_model"
        train = evaluate(model, args.task, 0, min(n, args.train_seeds), log)
        held = evaluate(model, args.task, args.held_out_seed, args.held_out, log)
        rows.append({
            "demos": n, "step": step, "train_minutes": train_s / 60 * step / args.steps,
            "train_success": train["success_rate"], "held_out_success": held["success_rate"],
            "held_out_episodes": held["episodes"], "grounding": held["grounding"],
        })  # fmt: skip
        print(f"demos {n:3d} step {step:5d} ~{rows[-1]['train_minutes']:5.1f} min: train "
              f"{train['successes']}/{train['episodes']}, held-out "
              f"{held['successes']}/{held['episodes']}", flush=True)  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for n in sorted({r["demos"] for r in rows}):
        rs = [r for r in rows if r["demos"] == n]
        x = [r["train_minutes"] for r in rs]
        ax.plot(x, [100 * r["train_success"] for r in rs], "o--", label=f"{n} demos: train")
        ax.plot(x, [100 * r["held_out_success"] for r in rs], "s-", label=f"{n} demos: held-out")
    ax.set_xlabel("CPU training time [min] (wall, shared 2-core VM)")
    ax.set_ylabel("success in the sim [%]")
    ax.set_ylim(-5, 105)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--demos", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--base", default="tiny")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--train-seeds", type=int, default=5, help="training layouts to score")
    ap.add_argument("--held-out", type=int, default=10, help="held-out layouts to score")
    ap.add_argument("--held-out-seed", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "learning")
    ap.add_argument("--name", default="learning", help="results/<name>.json and .png")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = [r for n in args.demos for r in one_run(args, n, args.work)]
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {"started": started, "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=2))
    plot(rows, RESULTS / f"{args.name}.png", f"{args.base} on {args.task}: success vs training")
    print("| demos | step | train min | train success | held-out success |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['demos']} | {r['step']} | {r['train_minutes']:.1f} | "
              f"{r['train_success']:.0%} | {r['held_out_success']:.0%} |")  # fmt: skip


if __name__ == "__main__":
    main()
