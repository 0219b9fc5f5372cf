"""The sim thread survives anything a command, a driver or a listener does: it reports the
error, holds the arm and goes on ticking; NaN handed to the drivers is refused there."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from app.runtime.drivers import JointTargetDriver
from app.runtime.sim_thread import Call, Reset, SetPaused, SimEvent, SimThread
from app.runtime.teleop import TeleopDriver
from scenes.env import TabletopEnv
from tests.support.wire_client import wait_for

NAN, INF = float("nan"), float("inf")


@pytest.fixture
def sim() -> Iterator[tuple[SimThread, list[SimEvent]]]:
    events: list[SimEvent] = []
    env = TabletopEnv()
    env.reset(0)
    sim = SimThread(env, on_event=events.append)
    sim.start()
    try:
        yield sim, events
    finally:
        sim.stop()
        sim.join(timeout=5.0)


def ticking(sim: SimThread, n: int = 30) -> None:
    ticks = sim.stats().ticks
    wait_for(lambda: sim.stats().ticks > ticks + n, f"{n} more control ticks", 30)
    assert sim.is_alive() and sim.error is None


class NanDriver:
    """A broken policy: NaN targets."""

    def next_target(self, env: TabletopEnv) -> np.ndarray:
        return np.full(6, NAN)

    def on_reset(self, env: TabletopEnv) -> None: ...


class WrongShape(NanDriver):
    def next_target(self, env: TabletopEnv) -> np.ndarray:
        return np.zeros(3)


class Raises(NanDriver):
    def next_target(self, env: TabletopEnv) -> np.ndarray:
        raise RuntimeError("driver blew up")


def test_bad_commands_are_reported_and_skipped(sim) -> None:
    sim, events = sim
    held = sim.latest().target.copy()
    sim.submit(Call(lambda env: 1 / 0))
    sim.submit(Reset("not a seed"))  # type: ignore[arg-type]
    sim.submit("not a command")  # type: ignore[arg-type]
    sim.submit(SetPaused(False))  # a good one after them still applies
    wait_for(lambda: sim.errors >= 3, "the three bad commands to be reported", 10)
    ticking(sim)
    texts = [e.text for e in events if e.level == "error"]
    assert any("Call failed" in t and "division by zero" in t for t in texts), texts
    assert any("Reset failed" in t for t in texts) and any("str failed" in t for t in texts)
    assert np.allclose(sim.latest().target, held)  # the arm holds


@pytest.mark.parametrize("driver", [NanDriver(), WrongShape(), Raises()])
def test_a_broken_driver_is_detached_and_the_arm_holds(sim, driver) -> None:
    sim, events = sim
    held = sim.latest().target.copy()
    sim.set_driver(driver)
    wait_for(lambda: sim.driver is None, "the broken driver to be detached", 10)
    ticking(sim)
    snap = sim.latest()
    assert np.all(np.isfinite(snap.qpos)) and np.allclose(snap.target, held)
    assert any("control stopped, the arm holds" in e.text for e in events)


def test_a_failing_listener_or_reporter_does_not_stop_it(sim) -> None:
    sim, events = sim
    sim.add_snapshot_listener(lambda snap: 1 / 0)
    ticking(sim)
    n = len(events)
    ticking(sim, 90)  # 3 s: the same error is reported once per REPORT_EVERY_S, not per tick
    assert len(events) - n <= 3 and sim.errors > 60

    def broken_reporter(event: SimEvent) -> None:
        raise RuntimeError("the UI is gone")

    sim._on_event = broken_reporter
    sim.submit(Call(lambda env: 1 / 0))
    ticking(sim)


def test_drivers_refuse_nan() -> None:
    env = TabletopEnv()
    joints = JointTargetDriver()
    for bad in (np.full(6, NAN), np.array([0, 0, 0, 0, 0, INF]), np.zeros(5)):
        with pytest.raises(ValueError, match="finite"):
            joints.set(bad)
    with pytest.raises(ValueError, match="finite"):
        joints.set_joint(0, NAN, env.target())
    with pytest.raises(ValueError, match="0..5"):
        joints.set_joint(7, 1.0, env.target())
    assert joints.get() is None  # nothing bad was kept
    teleop = TeleopDriver(env.model)
    with pytest.raises(ValueError, match="finite"):
        teleop.set_gripper(NAN)
    with pytest.raises(ValueError, match="finite"):
        teleop.jog(np.array([INF, 0.0, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        teleop.set_target(np.array([NAN, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    assert teleop.status().following is False
    out = teleop.next_target(env)
    assert out is not None and np.all(np.isfinite(out))
