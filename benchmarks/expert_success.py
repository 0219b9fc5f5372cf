"""Success rate, sim time to success and wall-clock speed of the scripted expert.

Runs `--episodes` seeded episodes per task, sequentially and without latency: observe, infer a
50-tick chunk, execute all of it, until the task succeeds or its time limit passes. Prints a
table and writes `benchmarks/results/expert_success.json`.

    .venv/bin/python benchmarks/expert_success.py --episodes 50
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy.expert.scripted import ScriptedExpert
from policy.types import Observation
from scenes.env import TabletopEnv
from scenes.tabletop import CONTROL_HZ
from scenes.tasks import Task, TaskSpec

DEFAULT_TASKS = ("pick_place(red)", "stack(red,blue)", "sort")
RESULTS = Path(__file__).parent / "results" / "expert_success.json"


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    sim_time_s: float  # [s] sim time until success (or the time limit)
    wall_s: float  # [s]


def run_episode(env: TabletopEnv, expert: ScriptedExpert, task: Task, seed: int) -> EpisodeResult:
    """One episode: reset from `seed`, then chunk after chunk until success or time out."""
    task.initialize_episode(env, np.random.default_rng(seed))
    expert.reset()
    limit = int(task.time_limit_s * CONTROL_HZ)
    instruction = task.default_instruction
    t0 = time.perf_counter()
    success = False
    while env.tick < limit and not success:
        snap = env.snapshot()
        obs = Observation(env.tick, snap.joints, instruction, cubes=snap.cubes)
        for action in expert.infer(obs).actions:
            env.step(action)
            if task.success(env):
                success = True
                break
    return EpisodeResult(seed, success, env.tick / CONTROL_HZ, time.perf_counter() - t0)


def summarise(results: list[EpisodeResult]) -> dict[str, float]:
    ok = [r.sim_time_s for r in results if r.success]
    sim = sum(r.sim_time_s for r in results)
    wall = sum(r.wall_s for r in results)
    return {
        "episodes": len(results),
        "success_rate": len(ok) / len(results),
        "time_to_success_mean_s": float(np.mean(ok)) if ok else float("nan"),
        "time_to_success_p90_s": float(np.percentile(ok, 90)) if ok else float("nan"),
        "x_real_time": sim / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), help="e.g. stack(red,blue)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    env = TabletopEnv()
    expert = ScriptedExpert(env.model)
    report: dict[str, object] = {"machine": platform.processor() or platform.machine()}
    print(f"{'task':18} {'success':>8} {'t_succ mean':>12} {'p90':>6} {'x real':>7}  failed seeds")
    for text in args.tasks:
        task = TaskSpec.parse(text).build()
        results = [run_episode(env, expert, task, seed) for seed in range(args.episodes)]
        s = summarise(results)
        failed = [r.seed for r in results if not r.success]
        print(
            f"{text:18} {s['success_rate']:8.0%} {s['time_to_success_mean_s']:11.1f}s "
            f"{s['time_to_success_p90_s']:5.1f}s {s['x_real_time']:6.1f}x  {failed}"
        )
        report[text] = {
            **s,
            "failed_seeds": failed,
            "episodes_detail": [asdict(r) for r in results],
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
