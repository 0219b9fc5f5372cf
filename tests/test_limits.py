"""`policy.runtime.limits`: the single-worker limit, exact for finite runs, against the
controller."""

from __future__ import annotations

import numpy as np
import pytest

from policy.runtime.controller import AsyncConfig, AsyncController
from policy.runtime.limits import (
    LinePolicy,
    delay_ticks,
    predicted_idle_fraction,
    predicted_idle_ticks,
)
from policy.runtime.workers import InlineWorker
from policy.types import Observation

FPS = 30
H = 50


def idle_ticks_of_a_run(d: int, g: float, n_actions: int) -> int:
    """Idle ticks the controller counts until its `n_actions`-th action executes."""
    c = AsyncController(
        InlineWorker(LinePolicy(0.01, H), d / FPS, FPS), H, AsyncConfig(threshold=g)
    )
    c.start("follow the line")
    state, executed, tick = np.zeros(6), 0, 0
    while executed < n_actions:
        action = c.step(tick, lambda task: Observation(tick, state.copy(), task))  # noqa: B023
        tick += 1
        if action is not None:
            executed, state = executed + 1, action
    return c.status().idle_ticks


@pytest.mark.parametrize("d", [0, 9, 24, 26, 36, 45, 60])
@pytest.mark.parametrize("g", [0.0, 0.3, 0.5, 0.7, 0.9, 1.0])
def test_finite_run_prediction_is_exact(d: int, g: float) -> None:
    for n in (1, 49, 50, 51, 87, 200):
        assert predicted_idle_ticks(n, d / FPS, g, H, FPS) == idle_ticks_of_a_run(d, g, n), n


@pytest.mark.parametrize(("latency_s", "g"), [(1.2, 0.5), (1.5, 0.7), (1.5, 0.9), (1.2, 0.0)])
def test_finite_runs_approach_the_steady_state(latency_s: float, g: float) -> None:
    """Short runs idle less than the steady state says (they start with a full queue and end
    before the last wait); long ones converge to it."""
    d = delay_ticks(latency_s, FPS)
    frac = predicted_idle_fraction(latency_s, g, H, FPS)

    def steady(n: int) -> float:  # the steady-state share of a run's ticks after startup
        return frac / (1.0 - frac) * n

    assert predicted_idle_ticks(90, latency_s, g, H, FPS) < 0.9 * steady(90)
    n = 20_000
    assert predicted_idle_ticks(n, latency_s, g, H, FPS) == pytest.approx(steady(n), rel=0.01)
    assert predicted_idle_ticks(n, latency_s, g, H, FPS) > 0 and d > H / 2


def test_no_idle_below_the_limit_and_bad_runs_refused() -> None:
    for g in (0.5, 0.7, 0.9):
        assert predicted_idle_ticks(10_000, 0.8, g, H, FPS) == 0
    with pytest.raises(ValueError, match="bad run"):
        predicted_idle_ticks(-1, 0.8, 0.5, H, FPS)
