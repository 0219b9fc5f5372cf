"""`AsyncController` with both workers: scheduling, instruction changes, errors, the limit."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from policy.runtime.controller import AsyncConfig, AsyncController, ControllerStatus
from policy.runtime.latency import LatencyPolicy
from policy.runtime.limits import delay_ticks, predicted_idle_fraction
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
