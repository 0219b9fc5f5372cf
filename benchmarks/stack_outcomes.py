"""How `stack` episodes end: where the top cube is when a policy fails, and how long it hovered.

Runs `eval`'s step-locked rollout (`app.runtime.rollout.run_episode`, no added latency) of each
`--policy` on `stack(<top>,<bottom>)` for `--episodes` seeds from `--seed`, at the settings
`eval` would use (`--threshold`, `--aggregate`, `--noise-scale` left out: the policy's card's,
else g 0.7, `weighted_average`, noise 1), and follows the top cube every control tick. Each
episode ends in one of:

- `stacked`: the task's success;
- `held above`: the top cube still in the air over the bottom one (its centre more than
  `HELD_DZ_M` above the bottom cube's and within `NEAR_M` of it in xy): it never let go;
- `on it, off centre`: resting on the bottom cube, more than the task's 1 cm off;
- `elsewhere`: lifted, and down on the table or still in the air away from the goal;
- `never lifted`: no cube raised.

It also reports the top cube's final xy offset from the bottom one [mm] and the time it hovered
[s]: ticks with the top cube above the release height (`HELD_DZ_M`) and within `NEAR_M` of the
goal in xy. Prints a table and writes `results/<name>.json`; `--plot FILE...` instead draws
the outcomes of result files already written as one bar each, into `results/<name>.png`;
`--by-yaw FILE...` prints their outcomes by how far the bottom cube's yaw starts from the arm's
natural jaw yaw over it (mod 90 deg, `partner_yaw_deg`): the wrist turn an expert that aligns
the two cubes asks for.

    .venv/bin/python benchmarks/stack_outcomes.py --policy starter --seed 5000 --episodes 50 \
        --name stack_outcomes_starter
    .venv/bin/python benchmarks/stack_outcomes.py --name stack_outcomes \
        --plot benchmarks/results/stack_outcomes_{previous,f1_old_labels,f1,starter}.json
    .venv/bin/python benchmarks/stack_outcomes.py \
        --by-yaw benchmarks/results/stack_outcomes_starter.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

RESULTS = ROOT / "benchmarks" / "results"
HELD_DZ_M = 0.035  # [m] top above bottom centre: over a resting stack (0.025) and its release
NEAR_M = 0.03  # [m] xy offset from the bottom cube that counts as "over the goal"
KINDS = ("stacked", "held above", "on it, off centre", "elsewhere", "never lifted")
COLOURS = ("tab:green", "tab:red", "tab:orange", "tab:gray", "lightgray")  # one per kind


def plot(files: list[Path], path: Path) -> None:
    """One horizontal bar per policy in `files` (written by this script), split by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = [(label, p["kinds"]) for f in files
            for label, p in json.loads(f.read_text())["policies"].items()]  # fmt: skip
    fig, ax = plt.subplots(figsize=(7, 0.6 * len(bars) + 1.4))
    for i, (_, kinds) in enumerate(bars):
        left = 0
        for kind, colour in zip(KINDS, COLOURS, strict=True):
            n = kinds.get(kind, 0)
            ax.barh(i, n, left=left, color=colour, label=kind if i == 0 else None)
            if n:
                ax.text(left + n / 2, i, str(n), ha="center", va="center", fontsize=8)
            left += n
    ax.set_yticks(range(len(bars)), [label for label, _ in bars])
    ax.invert_yaxis()
    ax.set_xlabel("episodes")
    first = json.loads(files[0].read_text())
    seeds = f"seeds {first['seed']}-{first['seed'] + first['episodes'] - 1}"
    ax.set_title(f"how {first['task']} episodes end ({seeds})", fontsize=9)
    ax.legend(ncol=3, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.35))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


YAW_BINS = ((0, 15), (15, 30), (30, 45))  # [deg] of `partner_yaw_deg`


def partner_yaw_deg(env, task, seed: int) -> float:
    """|bottom cube's yaw - the arm's natural jaw yaw at it| mod 90 [deg] at `seed`'s start."""
    from policy.expert.grasp import natural_yaw, quat_yaw

    env.reset(seed)
    task.initialize_episode(env, np.random.default_rng(seed))
    bottom = env.snapshot().cubes[task.bottom]
    d = np.degrees(quat_yaw(bottom[3:]) - natural_yaw(bottom[:3]))
    return float(abs((d + 45) % 90 - 45))


def by_yaw(files: list[Path]) -> None:
    """Print each result file's outcomes by `partner_yaw_deg` bin."""
    from scenes.env import TabletopEnv
    from scenes.tasks import TaskSpec

    env = TabletopEnv()
    print("| policy | partner yaw [deg] | episodes | " + " | ".join(KINDS) + " |")
    print("|---|---|---|" + "---|" * len(KINDS))
    for f in files:
        result = json.loads(f.read_text())
        task = TaskSpec.parse(result["task"]).build()
        for label, p in result["policies"].items():
            yaws = {r["seed"]: partner_yaw_deg(env, task, r["seed"]) for r in p["episodes"]}
            for lo, hi in YAW_BINS:
                rows = [r for r in p["episodes"] if lo <= yaws[r["seed"]] < hi]
                kinds = Counter(r["kind"] for r in rows)
                counts = " | ".join(str(kinds.get(k, 0)) for k in KINDS)
                print(f"| {label} | {lo}-{hi} | {len(rows)} | {counts} |")


def trace_episode(env, task, policy, seed: int, settings: dict) -> dict:
    """One episode's outcome kind, final offset [mm] and hover time [s]."""
    from app.runtime.rollout import run_episode
    from scenes.tabletop import CONTROL_HZ, CUBE_HALF

    hover = 0
    step = env.step

    def traced(action):  # the env's own step, then where the top cube is
        nonlocal hover
        step(action)
        top, bottom = env.cube_pos(task.top), env.cube_pos(task.bottom)
        if top[2] - bottom[2] > HELD_DZ_M and np.linalg.norm(top[:2] - bottom[:2]) < NEAR_M:
            hover += 1

    env.step = traced
    try:
        r = run_episode(env, task, policy, seed=seed, **settings)
    finally:
        del env.step  # the instance attribute; the class's method again
    top, bottom = env.cube_pos(task.top), env.cube_pos(task.bottom)
    dxy = float(np.linalg.norm(top[:2] - bottom[:2]))
    dz = float(top[2] - bottom[2])
    if r.success:
        kind = "stacked"
    elif r.lifted is None:
        kind = "never lifted"
    elif dz > HELD_DZ_M and dxy < NEAR_M:
        kind = "held above"
    elif abs(dz - 2 * CUBE_HALF) < 0.01 and dxy < 2 * CUBE_HALF:
        kind = "on it, off centre"
    else:
        kind = "elsewhere"
    return {"seed": seed, "success": r.success, "kind": kind, "lifted": r.lifted,
            "dxy_mm": 1000 * dxy, "dz_mm": 1000 * dz,
            "hover_s": hover / CONTROL_HZ}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", nargs="+", default=["starter"], help="policies (LABEL=PATH ok)")
    ap.add_argument("--task", default="stack(red,blue)")
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--threshold", type=float, help="async g (default: the card's, else 0.7)")
    ap.add_argument("--aggregate", help="default: the card's, else weighted_average")
    ap.add_argument("--noise-scale", type=float, help="default: the card's, else 1")
    ap.add_argument("--inference", default="stock")
    ap.add_argument("--name", default="stack_outcomes")
    ap.add_argument("--plot", type=Path, nargs="+", metavar="FILE", help="only plot these")
    ap.add_argument("--by-yaw", type=Path, nargs="+", metavar="FILE",
                    help="only print these files' outcomes by partner yaw")  # fmt: skip
    args = ap.parse_args()
    if args.by_yaw:
        by_yaw(args.by_yaw)
        return
    if args.plot:
        plot(args.plot, RESULTS / f"{args.name}.png")
        print(f"wrote {RESULTS / f'{args.name}.png'}")
        return

    from app.runtime.policies import load_policy
    from policy.runtime.controller import AsyncConfig, recommended_async
    from policy.runtime.threads import torch_threads
    from scenes.env import TabletopEnv
    from scenes.tasks import Stack, TaskSpec

    task = TaskSpec.parse(args.task).build()
    if not isinstance(task, Stack):
        ap.error(f"--task must be a stack task, got {args.task!r}")
    env = TabletopEnv()
    out: dict = {"task": args.task, "seed": args.seed, "episodes": args.episodes, "policies": {}}
    with torch_threads(1):  # eval's default: outcomes depend on the thread count
        for spec in args.policy:
            label, _, path = spec.rpartition("=")
            label, path = (label or path), path
            policy = load_policy(path, env.model, inference=args.inference, wait=True,
                                 say=lambda text: print(text, file=sys.stderr))  # fmt: skip
            card = recommended_async(policy) or AsyncConfig()
            settings = {
                "threshold": card.threshold if args.threshold is None else args.threshold,
                "aggregate": card.aggregate if args.aggregate is None else args.aggregate,
            }
            if args.noise_scale is not None:
                policy.noise_scale = args.noise_scale
            rows = [
                trace_episode(env, task, policy, s, settings)
                for s in tqdm(range(args.seed, args.seed + args.episodes), desc=label, unit="ep")
            ]
            out["policies"][label] = {
                "path": path, **settings, "noise_scale": getattr(policy, "noise_scale", None),
                "kinds": dict(Counter(r["kind"] for r in rows)), "episodes": rows,
            }  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1))
    print(f"| policy | {' | '.join(KINDS)} | held above: median offset [mm] | median hover [s] |")
    print("|---|" + "---|" * (len(KINDS) + 2))
    for label, p in out["policies"].items():
        held = [r for r in p["episodes"] if r["kind"] == "held above"]
        off = f"{np.median([r['dxy_mm'] for r in held]):.0f}" if held else "-"
        hov = np.median([r["hover_s"] for r in p["episodes"] if not r["success"]] or [0.0])
        counts = " | ".join(str(p["kinds"].get(k, 0)) for k in KINDS)
        print(f"| {label} | {counts} | {off} | {hov:.1f} |")


if __name__ == "__main__":
    main()
