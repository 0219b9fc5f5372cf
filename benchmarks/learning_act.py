"""The peer learner: lerobot's ACT on the starter's data and CPU budget, scored in our sim.

The same three datasets `benchmarks/learning_starter.py` trains the starter on
(`WORK/data/pp_<colour>`, 30 scripted-expert demos of `pick_place` per colour; made here by
the same `demos` commands if missing), merged with lerobot's own `aggregate_datasets`
(`policy.train.data.merge_datasets`). Every step is lerobot's own tool, in a subprocess, and is
skipped when its output exists in `WORK/act` (so a run can be resumed):
- `lerobot-train --policy.type=act` from scratch (no pretrained ResNet offline:
  `--policy.pretrained_backbone_weights=null`), 50-step chunks executed whole like SmolVLA's,
  batch `--batch-size`, lr `--lr` (lerobot's ACT default, 1e-5, is for 100k-step runs), a
  checkpoint every `--save-every` steps, `--num_workers=0`, on the CPU;
- `lerobot-eval` of every checkpoint in our sim through the env plugin
  (`plugins/lerobot_env_so100_tabletop`, `--env.task=pick_place(<colour>)`) on `--held-out`
  layouts per colour from seed 5000: the held-out seeds of the starter's table. lerobot-eval
  steps synchronously (a chunk, then the next), where our `eval` of the starter overlaps them
  (threshold 0.7); ACT reads no instruction, so it cannot know which colour is asked for. The
  cameras render every 50 ticks (`--env.image_stride=50`), at each chunk's first tick: what
  the policy sees is the same, and eval costs a fiftieth of the rendering.

Prints a table and writes `results/<name>.json` and `<name>.png` (success against training
minutes: the run's wall time on this shared 2-core VM, pro rata per step).

    .venv/bin/python benchmarks/learning_act.py --work benchmarks/out/starter --steps 250
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.learning_starter, policy.train

from benchmarks.learning_starter import CLI, COLOURS, RESULTS, plot, run  # noqa: E402
from policy.train.data import check_datasets, merge_datasets  # noqa: E402

BIN = Path(sys.executable).parent


def datasets(work: Path, demos: int, log: Path) -> Path:
    """The starter's three datasets (made if missing), merged once into `WORK/act/merged`."""
    roots = []
    for colour, seed in COLOURS.items():
        data = work / "data" / f"pp_{colour}"
        if not data.exists():
            run([*CLI, "demos", "--task", f"pick_place({colour})", "--episodes", str(demos),
                 "--seed", str(seed), "--out", str(data), "--json"], log)  # fmt: skip
        roots.append(data)
    merged = work / "act" / "merged"
    if not merged.exists():
        merge_datasets(check_datasets(roots), merged)
    return merged


def train_act(
    data: Path,
    out: Path,
    steps: int,
    save_every: int,
    batch_size: int,
    lr: float,
    seed: int,
    log: Path,
) -> None:
    """`lerobot-train` of ACT from scratch on the dataset `data` into the run dir `out`."""
    run([str(BIN / "lerobot-train"), "--policy.type=act",
         "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=50",
         "--policy.n_action_steps=50", f"--policy.optimizer_lr={lr:g}",
         f"--policy.optimizer_lr_backbone={lr:g}", "--policy.device=cpu",
         "--policy.push_to_hub=false", f"--dataset.repo_id=local/{data.name}",
         f"--dataset.root={data}", f"--batch_size={batch_size}", f"--steps={steps}",
         f"--save_freq={save_every or steps}", "--log_freq=10",
         "--dataset.video_backend=pyav", "--num_workers=0", "--wandb.enable=false",
         f"--seed={seed}", f"--output_dir={out}"], log)  # fmt: skip


def eval_act(model: Path, task: str, episodes: int, seed: int, out: Path, log: Path) -> list[bool]:
    """`lerobot-eval` of the ACT checkpoint `model` on `task` (a task spec), `episodes` layouts
    from `seed`, into `out` (skipped when its `eval_info.json` exists): a success per episode."""
    info = out / "eval_info.json"
    if not info.is_file():
        run([str(BIN / "lerobot-eval"), f"--policy.path={model}", "--policy.device=cpu",
             "--env.type=so100_tabletop", f"--env.task={task}",
             "--env.image_stride=50",  # = n_action_steps: fresh cameras at every chunk
             f"--eval.n_episodes={episodes}", "--eval.batch_size=1", f"--seed={seed}",
             f"--output_dir={out}"], log)  # fmt: skip
    (per_task,) = json.loads(info.read_text())["per_task"]
    return [bool(s) for s in per_task["metrics"]["successes"]]


def train(args: argparse.Namespace, merged: Path, log: Path) -> tuple[Path, float]:
    """`lerobot-train` of ACT (skipped if done): the run dir and its wall time [s]."""
    out = args.work / "act" / "run"
    timing = args.work / "act" / "train_s.json"
    if not timing.is_file():
        t0 = time.monotonic()
        train_act(merged, out, args.steps, args.save_every, args.batch_size, args.lr, args.seed,
                  log)  # fmt: skip
        timing.write_text(json.dumps({"train_s": time.monotonic() - t0}))
    return out, float(json.loads(timing.read_text())["train_s"])


def evaluate(model: Path, colour: str, args: argparse.Namespace, log: Path) -> list[bool]:
    """`lerobot-eval` of `model` on `pick_place(colour)`, seeds from `--held-out-seed` (cached):
    one success flag per episode."""
    step = model.parent.name
    out = args.work / "act" / "evals" / f"{step}_{colour}_s{args.held_out_seed}_n{args.held_out}"
    return eval_act(model, f"pick_place({colour})", args.held_out, args.held_out_seed, out, log)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "starter")
    ap.add_argument("--demos", type=int, default=30, help="demonstrations per colour")
    ap.add_argument("--steps", type=int, default=250, help="about 30 min of one core here")
    ap.add_argument("--save-every", type=int, default=0, help="0: one checkpoint, at the end")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--held-out", type=int, default=10, help="held-out layouts per colour")
    ap.add_argument("--held-out-seed", type=int, default=5000)
    ap.add_argument("--name", default="learning_act", help="results/<name>.json and .png")
    args = ap.parse_args()
    (args.work / "act").mkdir(parents=True, exist_ok=True)
    log = args.work / "act" / "log.txt"
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    run_dir, train_s = train(args, datasets(args.work, args.demos, log), log)
    ckpts = sorted((run_dir / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    rows = []
    for ck in ckpts:
        step = int(ck.name)
        row: dict = {"step": step, "train_minutes": train_s / 60 * step / args.steps}
        wins = total = 0
        for colour in COLOURS:
            flags = evaluate(ck / "pretrained_model", colour, args, log)
            row[f"{colour}_success"] = sum(flags) / len(flags)
            wins, total = wins + sum(flags), total + len(flags)
        row.update(held_out_success=wins / total, held_out_episodes=total)
        rows.append(row)
        print(f"step {step:5d} ~{row['train_minutes']:5.1f} min: held-out {wins}/{total}",
              flush=True)  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {"started": started, "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=2))
    plot(rows, RESULTS / f"{args.name}.png", f"ACT from scratch (lr {args.lr:g}), "
         f"{args.demos} demos x 3 colours, pick_place")  # fmt: skip
    print("| step | train min | held-out success | red | green | blue |\n|---|---|---|---|---|---|")
    for r in rows:
        cells = [f"{r[f'{c}_success']:.0%}" for c in COLOURS]
        print(f"| {r['step']} | {r['train_minutes']:.1f} | {r['held_out_success']:.0%} | "
              + " | ".join(cells) + " |")  # fmt: skip


if __name__ == "__main__":
    main()
