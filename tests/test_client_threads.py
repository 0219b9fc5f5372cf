"""The async controller with a real `ThreadWorker`: wall-clock latency, ticks that never wait
for inference, commands from other threads, and the single-worker limit (split from
test_client.py, whose helpers it uses)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from policy.runtime.controller import AsyncConfig, AsyncController, ControllerStatus
from policy.runtime.latency import LatencyPolicy
from policy.runtime.limits import predicted_idle_fraction
from policy.runtime.workers import InlineWorker, ThreadWorker
from policy.types import ActionChunk, Observation
from tests.test_client import Arm, RampPolicy, inline, wait_for

FPS = 30
STEP = np.array([0.5, -0.25, 0.1, 0.0, 0.2, 0.3])  # (6,) SO-100 units per action


def test_thread_worker_round_trip_with_wall_clock_latency() -> None:
    """The latency shown is the wall time from request to answer: at least the policy's 30 ms,
    and, one request being in flight at a time, the latencies add up to no more than the run."""
    arm, policy = Arm(), RampPolicy(chunk_size=20)
    with ThreadWorker(LatencyPolicy(policy, 0.03)) as worker:
        c = AsyncController(worker, 20, AsyncConfig(0.7))
        t0 = time.perf_counter()
        c.start("pick")
        executed = wait_for(c, arm, lambda s: s.chunks_received >= 5)
        s = c.status()
        run_s = time.perf_counter() - t0  # [s]
    assert executed == list(range(len(executed)))
    assert s.latency_mean_s >= 0.03 and s.latency_p95_s >= 0.03
    assert s.latency_mean_s * s.chunks_received <= run_s, (s, run_s)
    assert s.startup_ticks > 0


class HeldPolicy(RampPolicy):
    """`infer` blocks until `release` is set (at most `hold_s` [s]); `computing` is set when
    it starts, `returned` when it has answered."""

    def __init__(self, hold_s: float) -> None:
        super().__init__()
        self.hold_s = hold_s
        self.computing, self.release, self.returned = (threading.Event() for _ in range(3))

    def infer(self, obs: Observation) -> ActionChunk:
        self.computing.set()
        self.release.wait(self.hold_s)
        chunk = super().infer(obs)
        self.returned.set()
        return chunk


def test_control_ticks_run_while_the_policy_computes() -> None:
    """A tick never waits for inference: 20 ticks run (holding the arm) while the threaded
    policy is still inside `infer`, and its chunk executes once it answers."""
    policy = HeldPolicy(hold_s=120.0)  # a tick that waited would return only after this
    with ThreadWorker(policy) as worker:
        c = AsyncController(worker, 50, AsyncConfig(0.7))
        c.start("pick")
        arm = Arm()
        assert arm.run(c, 1) == []  # tick 0 asks for the first chunk
        assert policy.computing.wait(timeout=60)
        assert arm.run(c, 20) == []  # held: nothing to execute yet
        assert not policy.returned.is_set() and worker.busy and c.status().in_flight
        policy.release.set()
        assert wait_for(c, arm, lambda s: s.actions_executed >= 5)[:5] == list(range(5))
    # positive control: the inline worker computes inside the tick, so its tick does wait
    inline_policy = HeldPolicy(hold_s=0.1)
    c = AsyncController(InlineWorker(inline_policy, 0.0, FPS), 50, AsyncConfig(0.7))
    c.start("pick")
    Arm().run(c, 1)
    assert inline_policy.returned.is_set()


def test_commands_from_another_thread_keep_the_arm_on_a_line() -> None:
    """A GUI thread restarts, retunes and reads while the control loop runs."""
    errors: list[BaseException] = []
    stop = threading.Event()
    policy, arm = RampPolicy(chunk_size=20), Arm()
    with ThreadWorker(policy) as worker:
        c = AsyncController(worker, 20, AsyncConfig(0.7))
        c.start("a")

        def gui() -> None:
            rng = np.random.default_rng(0)
            aggregates = ["weighted_average", "latest_only", "average", "conservative"]
            while not stop.is_set():
                try:
                    c.set_threshold(float(rng.choice([0.0, 0.5, 0.7, 0.9])))
                    c.set_aggregate(str(rng.choice(aggregates)))
                    if rng.random() < 0.05:
                        c.start(str(rng.choice(["a", "b"])))
                    c.status(), c.planned()
                except BaseException as e:  # reported below
                    errors.append(e)
                time.sleep(0.0003)

        thread = threading.Thread(target=gui)
        thread.start()
        targets, deadline = [], time.perf_counter() + 60.0  # [s] bounds a failure only
        while len(targets) < 200 and time.perf_counter() < deadline:
            action = c.step(arm.tick, arm.observe)
            if action is not None:
                targets.append(action)
                arm.state = action
            arm.tick += 1
            time.sleep(0.0003)
        stop.set()
        thread.join()
    assert not errors
    assert len(targets) == 200 and c.status().errors == 0, (arm.tick, c.status())
    np.testing.assert_allclose(np.diff(targets, axis=0), np.tile(STEP, (len(targets) - 1, 1)))


def test_latency_policy_takes_the_time() -> None:
    p = LatencyPolicy(RampPolicy(), 0.05)
    t0 = time.perf_counter()
    chunk = p.infer(Observation(0, np.zeros(6), "pick"))
    assert time.perf_counter() - t0 >= 0.05 and chunk.timings["latency"] >= 0.05
    assert p.chunk_size == 50
    with pytest.raises(ValueError):
        LatencyPolicy(RampPolicy(), -1.0)


# ---- the limit of issue 4 (step-locked) ------------------------------------------------------
def long_run(latency_s: float, g: float, ticks: int) -> ControllerStatus:
    arm, policy = Arm(), RampPolicy(chunk_size=50)
    c = inline(policy, latency_s, g)
    c.start("pick")
    arm.run(c, ticks)
    return c.status()


def test_no_idle_ticks_below_the_limit() -> None:
    s = long_run(0.5, 0.7, 900)
    assert s.startup_ticks == 15 and s.idle_ticks == 0


@pytest.mark.parametrize("g", [0.0, 0.5, 0.7, 0.9])
def test_idle_ticks_match_the_prediction_past_the_limit(g: float) -> None:
    ticks = 1800  # 60 s
    s = long_run(1.5, g, ticks)
    predicted = predicted_idle_fraction(1.5, g, 50, FPS) * (ticks - s.startup_ticks)
    assert s.idle_ticks == pytest.approx(predicted, rel=0.10)
    assert math.isclose(s.latency_mean_s, 1.5)
