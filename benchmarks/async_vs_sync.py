"""Asynchronous against synchronous inference with the scripted expert, next to the limit.

For each task, compute latency L and threshold g (g = 0 is synchronous), runs seeded episodes
through `app.runtime.rollout.run_episode` (step-locked latency: sim time, not wall clock) and
reports success rate, mean completion time, idle ticks and chunks, next to the single-worker limit
of `policy.runtime.limits`: the predicted idle ticks, and the best possible completion time of each
seed (its synchronous execution time, i.e. sync time minus sync waiting, plus one latency D / fps).
The predicted idle ticks are exact for a run of as many actions as the episode executed
(`policy.runtime.limits.predicted_idle_ticks`: the startup and the last, partial chunk included).

    .venv/bin/python benchmarks/async_vs_sync.py [--episodes 10] [--workers 2]

With the default 10 episodes per cell (3 tasks x 5 latencies x 4 thresholds = 600 episodes) it
takes about 6 minutes on 2 cores (measured: 1800 episodes in 18 min on 2 cores shared with other
jobs). `--merge` adds the runs of an earlier JSON, e.g. 50 seeds at L <= 0.8:

    .venv/bin/python benchmarks/async_vs_sync.py --episodes 50 --latencies 0 0.3 0.8 --out a.json
    .venv/bin/python benchmarks/async_vs_sync.py --latencies 1.2 1.5 --merge a.json

Writes benchmarks/results/async_vs_sync.json and async_vs_sync.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from policy.runtime.limits import delay_ticks, predicted_idle_fraction, predicted_idle_ticks

FPS = 30
H = 50
TASKS = ("pick_place(red)", "stack(red,blue)", "sort")
LATENCIES_S = (0.0, 0.3, 0.8, 1.2, 1.5)
THRESHOLDS = (0.0, 0.5, 0.7, 0.9)
RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Run:
    """One episode of one cell."""

    task: str
    latency_s: float  # [s]
    threshold: float  # g
    seed: int
    success: bool
    time_s: float  # [s] sim time at success or the time limit
    waiting_ticks: int  # held for want of an action, the first chunk's wait included
    idle_ticks: int  # held after the first chunk arrived
    ticks: int
    chunks: int
    wall_s: float  # [s]


_WORKER: dict[str, object] = {}


def _init() -> None:
    from policy.expert.scripted import ScriptedExpert
    from scenes.env import TabletopEnv

    env = TabletopEnv()
    _WORKER["env"], _WORKER["expert"] = env, ScriptedExpert(env.model)


def _run(job: tuple[str, float, float, int]) -> Run:
    from app.runtime.rollout import run_episode
    from scenes.tasks import TaskSpec

    spec, latency_s, g, seed = job
    task = TaskSpec.parse(spec).build()
    t0 = time.perf_counter()
    r = run_episode(
        _WORKER["env"], task, _WORKER["expert"], seed=seed, latency_s=latency_s, threshold=g
    )  # type: ignore[arg-type]
    return Run(
        spec, latency_s, g, seed, r.success, r.time_s, r.waiting_ticks, r.idle_ticks, r.ticks,
        r.chunks, time.perf_counter() - t0,
    )  # fmt: skip


def summarise(runs: list[Run], sync: dict[tuple[str, int], Run]) -> dict[str, float]:
    """One cell's numbers; `sync` holds the L = 0, g = 0 run of each (task, seed)."""
    ok = [r for r in runs if r.success]
    lat, g = runs[0].latency_s, runs[0].threshold
    d = delay_ticks(lat, FPS)
    frac = predicted_idle_fraction(lat, g, H, FPS)
    # Best possible per seed: the synchronous execution time plus one latency.
    best = [
        sync[(r.task, r.seed)].time_s - sync[(r.task, r.seed)].waiting_ticks / FPS + d / FPS
        for r in ok
        if sync[(r.task, r.seed)].success
    ]
    ok_sync = [r for r in ok if sync[(r.task, r.seed)].success]
    mean = float(np.mean([r.time_s for r in ok])) if ok else math.nan
    mean_both = float(np.mean([r.time_s for r in ok_sync])) if ok_sync else math.nan
    best_mean = float(np.mean(best)) if best else math.nan
    return {
        "episodes": len(runs),
        "success_rate": len(ok) / len(runs),
        "mean_time_s": mean,
        "best_possible_s": best_mean,
        "vs_best": mean_both / best_mean - 1.0 if best else math.nan,
        "idle_ticks": float(np.mean([r.idle_ticks for r in runs])),
        # Exact for a run of that many actions (startup and the last partial chunk included);
        # the steady-state share of the ticks after the first chunk for comparison.
        "predicted_idle_ticks": float(
            np.mean([predicted_idle_ticks(r.ticks - r.waiting_ticks, lat, g, H, FPS) for r in runs])
        ),
        "predicted_idle_ticks_steady": float(np.mean([frac * (r.ticks - d) for r in runs])),
        "chunks": float(np.mean([r.chunks for r in runs])),
        "failed_seeds": [r.seed for r in runs if not r.success],
    }


def plot(cells: list[dict], tasks: tuple[str, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        rows = [c for c in cells if c["task"] == task]
        for g in sorted({c["threshold"] for c in rows}):
            pts = sorted((c["latency_s"], c["mean_time_s"]) for c in rows if c["threshold"] == g)
            label = "sync (g=0)" if g == 0 else f"async g={g:g}"
            ax.plot(*zip(*pts, strict=True), marker="o", label=label, ls="-" if g else "--")
        best = sorted((c["latency_s"], c["best_possible_s"]) for c in rows if c["threshold"] == 0.0)
        ax.plot(*zip(*best, strict=True), color="k", lw=2, alpha=0.4, label="best possible")
        ax.set(title=task, xlabel="compute latency L [s]", ylabel="mean completion time [s]")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle("Scripted expert: completion time vs latency (H = 50, 30 Hz, one worker)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=10, help="seeds per cell")
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--latencies", nargs="*", type=float, default=list(LATENCIES_S))
    ap.add_argument("--thresholds", nargs="*", type=float, default=list(THRESHOLDS))
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=RESULTS / "async_vs_sync.json")
    ap.add_argument(
        "--merge", type=Path, help="add the runs of an earlier JSON (e.g. more seeds at low L)"
    )
    args = ap.parse_args()
    old = [Run(**r) for r in json.loads(args.merge.read_text())["runs"]] if args.merge else []
    has_ref = any(r.latency_s == 0.0 and r.threshold == 0.0 for r in old)
    if not has_ref and (0.0 not in args.thresholds or 0.0 not in args.latencies):
        ap.error("the sweep needs g = 0 and L = 0 (the synchronous reference)")

    jobs = [
        (t, lat, g, s)
        for t in args.tasks
        for lat in args.latencies
        for g in args.thresholds
        for s in range(args.episodes)
    ]
    t0 = time.perf_counter()
    with Pool(args.workers, initializer=_init) as pool:
        new = pool.map(_run, jobs, chunksize=4)
    wall = time.perf_counter() - t0
    done = {(r.task, r.latency_s, r.threshold, r.seed) for r in new}
    runs = [r for r in old if (r.task, r.latency_s, r.threshold, r.seed) not in done] + new
    args.latencies = sorted({r.latency_s for r in runs})
    args.thresholds = sorted({r.threshold for r in runs})
    sync = {(r.task, r.seed): r for r in runs if r.latency_s == 0.0 and r.threshold == 0.0}

    cells = []
    print(f"H = {H}, {FPS} Hz; time = mean over successes; best = sync execution + latency")
    print(f"{'task':16} {'L [s]':>5} {'g':>4} {'eps':>3} {'success':>7} {'time':>6} {'best':>6} "
          f"{'vs best':>7} {'idle':>6} {'pred':>6} {'chunks':>6}  failed")  # fmt: skip
    for t in args.tasks:
        for lat in args.latencies:
            for g in args.thresholds:
                cell = [r for r in runs if (r.task, r.latency_s, r.threshold) == (t, lat, g)]
                if not cell:
                    continue
                s = {"task": t, "latency_s": lat, "threshold": g, **summarise(cell, sync)}
                cells.append(s)
                mode = "sync" if g == 0 else f"{g:.1f}"
                print(
                    f"{t:16} {lat:5.2f} {mode:>4} {s['episodes']:3d} {s['success_rate']:7.0%} "
                    f"{s['mean_time_s']:6.2f} {s['best_possible_s']:6.2f} {s['vs_best']:+7.1%} "
                    f"{s['idle_ticks']:6.1f} {s['predicted_idle_ticks']:6.1f} "
                    f"{s['chunks']:6.1f}  {s['failed_seeds']}"
                )
    sim = sum(r.time_s for r in new)
    cpu = sum(r.wall_s for r in new)
    print(f"{len(new)} episodes in {wall:.0f} s wall on {args.workers} workers; "
          f"{sim / cpu:.1f}x real time per worker (sim s / wall s, no video)")  # fmt: skip
    meta = {
        "chunk_size": H,
        "fps": FPS,
        "episodes_per_cell": args.episodes,
        "merged_from": str(args.merge) if args.merge else None,
        "workers": args.workers,
        "wall_s": wall,
        "x_real_time_per_worker": sim / cpu,
        "machine": platform.processor() or platform.machine(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"meta": meta, "cells": cells, "runs": [asdict(r) for r in runs]}, indent=1)
    )
    png = args.out.with_suffix(".png")
    plot(cells, tuple(args.tasks), png)
    print(f"wrote {args.out} and {png}")


if __name__ == "__main__":
    main()
