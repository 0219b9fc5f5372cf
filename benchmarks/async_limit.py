"""How close the `AsyncController` comes to the single-worker limit of issue 4.

Sweeps compute latency L x threshold g with a trivial policy (a straight joint-space line,
continued from the measured joints, H = 50) on a perfectly tracking arm, step-locked at 30 Hz
(`InlineWorker`): no physics, so only the scheduler is measured. Reports, after the first
chunk's wait, the idle ticks and actions per second against `policy.runtime.limits`.

    .venv/bin/python benchmarks/async_limit.py [--seconds 60]

Writes benchmarks/results/async_limit.json.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy.runtime.controller import AsyncConfig, AsyncController
from policy.runtime.limits import (
    LinePolicy,
    delay_ticks,
    predicted_actions_per_s,
    predicted_idle_fraction,
)
from policy.runtime.workers import InlineWorker
from policy.types import Observation

FPS = 30
H = 50
LATENCIES_S = (0.0, 0.3, 0.8, 1.2, 1.5)
THRESHOLDS = (0.0, 0.5, 0.7, 0.9)
STEP = np.array([0.1, -0.05, 0.05, 0.0, 0.02, 0.01])  # (6,) SO-100 units per action
RESULTS = Path(__file__).resolve().parent / "results" / "async_limit.json"


@dataclass(frozen=True)
class Row:
    latency_s: float  # [s]
    threshold: float  # g
    delay_ticks: int
    ticks: int  # after the first chunk arrived
    idle_ticks: int
    predicted_idle_ticks: float
    actions_per_s: float  # [1/s] after the first chunk arrived
    predicted_actions_per_s: float  # [1/s]
    chunks: int
    on_plan: bool  # every action executed once, in order, on the line


def measure(latency_s: float, g: float, seconds: float) -> Row:
    controller = AsyncController(
        InlineWorker(LinePolicy(STEP, H), latency_s, FPS), H, AsyncConfig(threshold=g)
    )
    controller.start("follow the line")
    state, executed, n_ticks = np.zeros(6), 0, round(seconds * FPS)
    on_plan = True
    for tick in range(n_ticks):
        action = controller.step(tick, lambda task: Observation(tick, state.copy(), task))  # noqa: B023
        if action is not None:
            executed += 1
            on_plan &= bool(np.allclose(action, executed * STEP))
            state = action
    s = controller.status()
    ticks = n_ticks - s.startup_ticks
    return Row(
        latency_s=latency_s,
        threshold=g,
        delay_ticks=delay_ticks(latency_s, FPS),
        ticks=ticks,
        idle_ticks=s.idle_ticks,
        predicted_idle_ticks=predicted_idle_fraction(latency_s, g, H, FPS) * ticks,
        actions_per_s=executed / (ticks / FPS),
        predicted_actions_per_s=predicted_actions_per_s(latency_s, g, H, FPS),
        chunks=s.chunks_received,
        on_plan=on_plan and executed == s.actions_executed,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="sim time per run [s]")
    args = parser.parse_args()
    rows = [measure(lat, g, args.seconds) for lat in LATENCIES_S for g in THRESHOLDS]
    print(f"H = {H}, {FPS} Hz, {args.seconds:g} s of sim time per run, after the first chunk")
    print(f"{'L [s]':>6} {'g':>4} {'D':>3} {'idle':>5} {'pred':>7} {'err':>6} "
          f"{'act/s':>6} {'pred':>6} {'chunks':>6} plan")  # fmt: skip
    for r in rows:
        err = (r.idle_ticks - r.predicted_idle_ticks) / max(r.predicted_idle_ticks, 1.0)
        mode = "sync" if r.threshold == 0 else f"{r.threshold:.1f}"
        print(
            f"{r.latency_s:6.2f} {mode:>4} {r.delay_ticks:3d} {r.idle_ticks:5d} "
            f"{r.predicted_idle_ticks:7.1f} {err:+6.1%} {r.actions_per_s:6.2f} "
            f"{r.predicted_actions_per_s:6.2f} {r.chunks:6d} {'ok' if r.on_plan else 'OFF'}"
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"chunk_size": H, "fps": FPS, "seconds": args.seconds, "policy": LinePolicy.name}
    RESULTS.write_text(json.dumps({"meta": meta, "rows": [asdict(r) for r in rows]}, indent=2))
    print(f"wrote {RESULTS}")
    if not all(r.on_plan for r in rows) or any(math.isnan(r.actions_per_s) for r in rows):
        raise SystemExit("some run left the plan")


if __name__ == "__main__":
    main()
