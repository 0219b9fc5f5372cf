"""A starter policy from scratch on `pick_place` of all three colours: success in the sim on
held-out layouts against CPU training time, per colour, and which cube it lifted.

Every step is the CLI a user runs, in a subprocess, and is skipped when its output exists in
`--work` (so a run can be resumed, or evaluated while it trains):
- `demos --task pick_place(<colour>) --episodes N` into `WORK/data/pp_<colour>` (seeds 0, 100,
  300 for red, green, blue: disjoint layouts); with `--recovery M`, also M demos per colour
  from recovery starts (`demos --start recovery`, seeds 2000, 2100, 2300) into
  `WORK/data/rec_<colour>`;
- `finetune --policy <base>` on the three datasets into `WORK/run`, a checkpoint every
  `--save-every` steps (the base's recipe, `policy/train/recipe.py`, unless `--steps` / `--lr`
  are given);
- `eval --inference stock` of every checkpoint on `--held-out` layouts per colour from seed
  5000 (never trained on), each result cached as `WORK/evals/<step>_<colour>_s<seed>_n<n>.json`
  (`_g<G>_<AGGREGATE>` added for settings other than the defaults), every checkpoint at the
  async settings `--threshold` / `--aggregate` (0.7, weighted_average: SmolVLA's), passed to
  each eval, so that a continuation of a carded base is not scored at its card's settings.

Prints a table and writes `results/<name>.json` and `<name>.png` (success against training
minutes; minutes are the run's wall time on this shared 2-core VM, pro rata per step).

    .venv/bin/python benchmarks/learning_starter.py --demos 30 --base small --save-every 1000
    .venv/bin/smolvla-playground pretrain --out pv   # then, on its vision-pretrained base:
    .venv/bin/python benchmarks/learning_starter.py --base pv/pretrained_model --steps 6000 \
        --work benchmarks/out/pretrained --name learning_pretrained --label "pretrained vision"
    # the starter's second stage: its demos plus recovery starts, from the first stage's end
    FIRST=benchmarks/out/pretrained/run/checkpoints/006000/pretrained_model
    .venv/bin/python benchmarks/learning_starter.py --base $FIRST --recovery 20 --steps 4000 \
        --lr 5e-4 --work benchmarks/out/recovery --name learning_recovery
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
COLOURS = {"red": 0, "green": 100, "blue": 300}  # first demo seed per colour
RECOVERY_SEED = 2000  # + the colour's: first seed of its recovery-start demos


def run(cmd: list[str], log: Path) -> str:
    """Run a command, its stderr appended to `log`; the last stdout line ("" if none) is
    returned."""
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=f, text=True)
        f.write(proc.stdout)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    lines = proc.stdout.strip().splitlines()
    return lines[-1] if lines else ""  # lerobot's own tools log on stderr only


def evaluate(model: Path, colour: str, args: argparse.Namespace, cache: Path, log: Path) -> dict:
    """`eval` of `model` on `pick_place(colour)`, `--held-out` seeds from `--held-out-seed`, at
    the async settings of `args` (cached)."""
    if not cache.is_file():
        task = f"pick_place({colour})"
        out = run([*CLI, "eval", "--policy", str(model), "--task", task, "--episodes",
                   str(args.held_out), "--seed", str(args.held_out_seed), "--inference", "stock",
                   "--threshold", f"{args.threshold:g}", "--aggregate", args.aggregate,
                   "--json"], log)  # fmt: skip
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(out)
    return json.loads(cache.read_text())


def train(args: argparse.Namespace, work: Path, log: Path) -> float:
    """Demos and the finetune (each skipped if done); the run's wall time [s] from its log."""
    datasets: list[Path] = []
    for colour, seed in COLOURS.items():
        kinds = (("pp", args.demos, seed, "home"),
                 ("rec", args.recovery, RECOVERY_SEED + seed, "recovery"))  # fmt: skip
        for prefix, n, first, start in kinds:
            data = work / "data" / f"{prefix}_{colour}"
            if n and not data.exists():
                run([*CLI, "demos", "--task", f"pick_place({colour})", "--episodes", str(n),
                     "--seed", str(first), "--start", start, "--out", str(data), "--json"],
                    log)  # fmt: skip
            if n:
                datasets.append(data)
    out = work / "run"
    timing = work / "train_s.json"
    if not out.exists():
        t0 = time.monotonic()
        steps = ["--steps", str(args.steps)] if args.steps else []
        steps += ["--lr", f"{args.lr:g}"] if args.lr else []
        data_args = [a for d in datasets for a in ("--dataset", str(d))]
        run([*CLI, "finetune", *data_args, "--policy", args.base, *steps, "--save-freq",
             str(args.save_every), "--out", str(out), "--device", "cpu"], log)  # fmt: skip
        timing.write_text(json.dumps({"train_s": time.monotonic() - t0}))
    return float(json.loads(timing.read_text())["train_s"])


def rows_for(args: argparse.Namespace, work: Path, train_s: float, log: Path) -> list[dict]:
    ckpts = sorted((work / "run" / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    last = int(ckpts[-1].name)
    if args.checkpoints:
        ckpts = [c for c in ckpts if int(c.name) in set(args.checkpoints)]
    rows = []
    for ck in ckpts:
        step = int(ck.name)
        row: dict = {"step": step, "train_minutes": train_s / 60 * step / last}
        lifted: dict[str, int] = {"instructed": 0, "other": 0, "none": 0}
        wins = total = 0
        for colour in COLOURS:
            tag = "" if (args.threshold, args.aggregate) == (0.7, "weighted_average") else (
                f"_g{args.threshold:g}_{args.aggregate}")  # fmt: skip
            name = f"{step:06d}_{colour}_s{args.held_out_seed}_n{args.held_out}{tag}.json"
            r = evaluate(ck / "pretrained_model", colour, args, work / "evals" / name, log)
            row[f"{colour}_success"] = r["successes"] / r["episodes"]
            wins, total = wins + r["successes"], total + r["episodes"]
            for e in r["per_episode"]:
                got = e["lifted"]
                lifted["none" if got is None else "instructed" if got == colour else "other"] += 1
        row.update(held_out_success=wins / total, held_out_episodes=total, lifted=lifted)
        rows.append(row)
        print(f"step {step:5d} ~{row['train_minutes']:5.1f} min: held-out {wins}/{total}, "
              f"lifted {lifted}", flush=True)  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    x = [r["train_minutes"] for r in rows]
    ax.plot(x, [100 * r["held_out_success"] for r in rows], "ko-", lw=2, label="all colours")
    for colour in COLOURS:
        ax.plot(x, [100 * r[f"{colour}_success"] for r in rows], "--", color=colour, label=colour)
    ax.set_xlabel("CPU training time [min] (wall, one core of a shared 2-core VM)")
    ax.set_ylabel("success on held-out layouts [%]")
    ax.set_ylim(-5, 105)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=30, help="demonstrations per colour")
    ap.add_argument("--recovery", type=int, default=0, help="recovery-start demos per colour")
    ap.add_argument("--base", default="small")
    ap.add_argument("--steps", type=int, default=0, help="0: the base's recipe")
    ap.add_argument("--lr", type=float, default=0.0, help="peak lr; 0: the base's recipe")
    ap.add_argument("--save-every", type=int, default=1000)
    ap.add_argument(
        "--checkpoints", type=int, nargs="*", default=[], help="steps to evaluate (default: all)"
    )
    ap.add_argument("--held-out", type=int, default=10, help="held-out layouts per colour")
    ap.add_argument("--held-out-seed", type=int, default=5000)
    ap.add_argument("--threshold", type=float, default=0.7, help="every eval's async g")
    ap.add_argument("--aggregate", default="weighted_average", help="every eval's aggregate")
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "starter")
    ap.add_argument("--name", default="learning_starter", help="results/<name>.json and .png")
    ap.add_argument("--label", default="", help="the plot's name for the base (default: --base)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    log = args.work / "log.txt"
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = rows_for(args, args.work, train(args, args.work, log), log)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {"started": started, "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=2))
    demos = f"{args.demos}" + (f" + {args.recovery} recovery" if args.recovery else "")
    title = f"{args.label or args.base + ' from scratch'}, {demos} demos x 3 colours, pick_place"
    plot(rows, RESULTS / f"{args.name}.png", title)
    print("| step | train min | held-out success | red | green | blue | lifted: instructed / "
          "other / none |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for r in rows:
        li = r["lifted"]
        print(f"| {r['step']} | {r['train_minutes']:.1f} | {r['held_out_success']:.0%} | "
              f"{r['red_success']:.0%} | {r['green_success']:.0%} | {r['blue_success']:.0%} | "
              f"{li['instructed']} / {li['other']} / {li['none']} |")  # fmt: skip


if __name__ == "__main__":
    main()
