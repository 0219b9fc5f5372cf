"""`AsyncController` with both workers: scheduling, instruction changes, errors, the limit."""

from __future__ import annotations

import time

import numpy as np
import pytest

from policy.runtime.controller import AsyncConfig, AsyncController
from policy.runtime.limits import delay_ticks
from policy.runtime.queue import UnknownAggregateError
from policy.runtime.workers import InferenceWorker, InlineWorker, ThreadWorker
from policy.types import ActionChunk, Observation

FPS = 30
STEP = np.array([0.5, -0.25, 0.1, 0.0, 0.2, 0.3])  # (6,) SO-100 units per action


class RampPolicy:
    """Plans a straight line from the measured state: action k = state + (k + 1) * STEP.

    With a perfectly tracking arm (the state is the last target) the action at action step s
    is x0 + (s + 1) * STEP whatever the latency, so any merge mistake shows.
    """

    name = "ramp"
    cameras: tuple[str, ...] = ()
    needs_cubes = False

    def __init__(self, chunk_size: int = 50) -> None:
        self.chunk_size = chunk_size
        self.calls: list[Observation] = []

    def infer(self, obs: Observation) -> ActionChunk:
        self.calls.append(obs)
        k = np.arange(1, self.chunk_size + 1)[:, None]  # (H, 1)
        return ActionChunk(obs.timestep, obs.state + k * STEP, obs.task)

    def reset(self) -> None:
        self.calls.clear()


class ContinuingRamp(RampPolicy):
    """A `ContinuingPolicy`: keeps the committed actions it is given, ramps on from them."""

    name = "continuing"

    def __init__(self) -> None:
        super().__init__()
        self.committed: list[int] = []  # len(queued) per infer_after call

    def infer_after(self, obs: Observation, queued: np.ndarray) -> ActionChunk:
        self.committed.append(len(queued))
        chunk = self.infer(obs)
        np.testing.assert_allclose(chunk.actions[: len(queued)], queued)  # on the same ramp
        return chunk


class FailingPolicy(RampPolicy):
    """Raises for the instruction "crash", returns NaN for "nan", ramps otherwise."""

    name = "failing"

    def infer(self, obs: Observation) -> ActionChunk:
        if obs.task == "crash":
            raise RuntimeError("the model exploded")
        if obs.task == "nan":
            return ActionChunk(obs.timestep, np.full((self.chunk_size, 6), np.nan), obs.task)
        return super().infer(obs)


class Arm:
    """A perfectly tracking arm: the state is the last target."""

    def __init__(self) -> None:
        self.state = np.zeros(6)
        self.tick = 0

    def observe(self, task: str) -> Observation:
        return Observation(self.tick, self.state.copy(), task)

    def run(self, controller: AsyncController, ticks: int, pace_s: float = 0.0) -> list[int]:
        """Run `ticks` control ticks; the action steps executed (by value), in order."""
        executed = []
        for _ in range(ticks):
            action = controller.step(self.tick, self.observe)
            if action is not None:
                executed.append(int(round((action[0]) / STEP[0])) - 1)
                self.state = action
            self.tick += 1
            if pace_s:
                time.sleep(pace_s)
        return executed


def inline(policy: RampPolicy, latency_s: float, g: float, agg: str = "weighted_average"):
    worker = InlineWorker(policy, latency_s, FPS)
    return AsyncController(worker, policy.chunk_size, AsyncConfig(g, agg))


# ---- scheduling ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "aggregate", ["weighted_average", "latest_only", "average", "conservative"]
)
@pytest.mark.parametrize(("latency_s", "g"), [(0.0, 0.7), (0.5, 0.7), (1.5, 0.7), (0.8, 0.0)])
def test_actions_follow_the_plan_at_any_latency(latency_s: float, g: float, aggregate: str) -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, latency_s, g, aggregate)
    c.start("pick")
    executed = arm.run(c, 400)
    assert executed == list(range(len(executed)))  # every step once, in order, on plan
    assert len(executed) > 100


def test_one_request_in_flight() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 1.0, g=1.0)  # g = 1 would ask every tick
    c.start("pick")
    arm.run(c, 30)  # ticks 0..29
    assert len(policy.calls) == 1 and c.status().in_flight
    arm.run(c, 1)  # tick 30: the chunk arrives, the next request goes out
    assert len(policy.calls) == 2
    assert [o.timestep for o in policy.calls] == [0, 30]  # each from the newest observation


@pytest.mark.parametrize(("latency_s", "g"), [(0.5, 0.7), (0.5, 0.9), (1.5, 0.7), (0.0, 0.9)])
def test_requests_carry_the_actions_that_execute_before_the_answer(
    latency_s: float, g: float
) -> None:
    """The committed prefix: as many queued actions as the last answer took ticks (or all
    of them when fewer are queued); none for the first request, nor at zero latency."""
    arm, policy = Arm(), ContinuingRamp()
    c = inline(policy, latency_s, g)
    c.start("pick")
    executed = arm.run(c, 300)
    assert executed == list(range(len(executed)))
    d = delay_ticks(latency_s, FPS)
    if d == 0:
        assert policy.committed == []  # nothing executes while a zero-latency answer computes
        return
    assert len(policy.calls) == len(policy.committed) + 1  # all but the first continue
    assert all(0 < n <= d for n in policy.committed)
    if d <= 50 // 2:  # below the limit the queue always covers the whole delay
        assert set(policy.committed) == {d}


def test_sync_waits_then_executes_every_action() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 0.5, g=0.0)
    c.start("pick")
    n_cycles, d, h = 4, delay_ticks(0.5, FPS), policy.chunk_size
    executed = arm.run(c, n_cycles * (d + h))
    s = c.status()
    assert executed == list(range(n_cycles * h))
    assert s.stale_dropped == 0 and s.overlaps_aggregated == 0
    assert s.chunks_received == n_cycles and s.startup_ticks == d
    assert s.idle_ticks == (n_cycles - 1) * d
    assert [o.timestep for o in policy.calls] == [k * (d + h) for k in range(n_cycles)]


def test_zero_latency_async_never_idles() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 0.0, g=0.7)
    c.start("pick")
    assert len(arm.run(c, 200)) == 200
    s = c.status()
    assert s.waiting_ticks == 0 and s.latency_mean_s == 0.0
    assert s.overlaps_aggregated > 0


def test_live_settings_are_validated() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 0.0, g=0.7)
    with pytest.raises(ValueError, match="threshold"):
        c.set_threshold(1.5)
    with pytest.raises(UnknownAggregateError, match="latest_only"):
        c.set_aggregate("median")
    with pytest.raises(UnknownAggregateError):
        AsyncConfig(aggregate="median")
    c.set_threshold(0.0)
    c.set_aggregate("latest_only")
    assert c.status().threshold == 0.0 and c.status().aggregate == "latest_only"
    c.start("pick")
    arm.run(c, 10)
    assert len(policy.calls) == 1  # g = 0 now: no refill while the queue holds 40 actions


# ---- instructions ----------------------------------------------------------------------------
def test_a_new_instruction_drops_the_queue_and_the_chunk_in_flight() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 0.5, g=0.7)
    c.start("pick red")
    arm.run(c, 20)  # first chunk (requested at tick 0) arrived at tick 15
    arm.run(c, 4)  # 50 - 9 = 41 queued > 35: no request yet
    assert c.status().queue_size > 0
    c.start("pick red")  # again, say: still a new run
    arm.run(c, 5)  # second request (tick 24) in flight
    c.start("pick blue")
    assert c.status().queue_size == 0 and not c.status().in_flight
    arm.run(c, 15)  # ticks 29..43: the red chunk arrives at tick 39, ignored; the arm holds
    s = c.status()
    assert s.results_ignored == 1 and s.queue_size == 0 and s.instruction == "pick blue"
    arm.run(c, 1)  # blue chunk, requested at tick 29, arrives at tick 44
    assert c.status().queue_size > 0
    assert policy.calls[-1].task == "pick blue"


def test_stop_holds_and_stops_asking() -> None:
    arm, policy = Arm(), RampPolicy()
    c = inline(policy, 0.2, g=0.7)
    c.start("pick")
    arm.run(c, 30)
    c.stop()
    calls, held = len(policy.calls), arm.run(c, 30)
    assert held == [] and len(policy.calls) == calls
    s = c.status()
    assert s.state == "idle" and s.idle_ticks == 0  # not running: holding is not idling


def test_done_chunk_ends_the_run_without_idle_ticks() -> None:
    class OneShot(RampPolicy):
        def infer(self, obs: Observation) -> ActionChunk:
            c = super().infer(obs)
            return ActionChunk(c.start_timestep, c.actions, c.instruction, done=True)

    arm, policy = Arm(), OneShot(chunk_size=20)
    c = inline(policy, 0.1, g=0.7)
    c.start("pick")
    assert len(arm.run(c, 60)) == 20
    s = c.status()
    assert s.state == "done" and s.idle_ticks == 0 and len(policy.calls) == 1


# ---- errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize("worker_kind", ["inline", "thread"])
@pytest.mark.parametrize(("bad", "message"), [("crash", "the model exploded"), ("nan", "NaN")])
def test_policy_errors_hold_the_arm_and_the_next_instruction_works(
    worker_kind: str, bad: str, message: str
) -> None:
    arm, policy = Arm(), FailingPolicy(chunk_size=10)
    worker: InferenceWorker
    worker = InlineWorker(policy, 0.0, FPS) if worker_kind == "inline" else ThreadWorker(policy)
    c = AsyncController(worker, policy.chunk_size, AsyncConfig(0.5))
    try:
        c.start(bad)
        assert wait_for(c, arm, lambda s: s.state == "error") == []  # held throughout
        s = c.status()
        assert message in (s.error or "") and s.errors == 1 and s.queue_size == 0
        assert arm.run(c, 5) == [] and len(policy.calls) <= 1  # no retry storm
        c.start("pick")
        executed = wait_for(c, arm, lambda s: s.actions_executed >= 10)
        assert executed[:10] == list(range(10))
        assert c.status().error is None and c.status().state == "running"
    finally:
        if isinstance(worker, ThreadWorker):
            worker.close()


def test_a_chunk_for_another_instruction_is_an_error() -> None:
    class Mislabelled(RampPolicy):
        def infer(self, obs: Observation) -> ActionChunk:
            c = super().infer(obs)
            return ActionChunk(c.start_timestep, c.actions, "something else")

    arm, c = Arm(), inline(Mislabelled(), 0.0, 0.7)
    c.start("pick")
    assert arm.run(c, 3) == []
    s = c.status()
    assert s.state == "error" and s.errors == 1 and s.results_ignored == 1
    assert "'something else'" in (s.error_line or "")


def wait_for(c: AsyncController, arm: Arm, cond, timeout_s: float = 60.0) -> list[int]:
    """Tick (1 ms apart) until `cond(status)`; the action steps executed meanwhile.
    `timeout_s` [s] only bounds a failure (2 shared cores can be slow)."""
    executed: list[int] = []
    deadline = time.perf_counter() + timeout_s
    while not cond(c.status()):
        assert time.perf_counter() < deadline, f"timed out: {c.status()}"
        executed += arm.run(c, 1, pace_s=0.001)
    return executed


# ---- the live worker -------------------------------------------------------------------------
