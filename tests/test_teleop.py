"""TeleopDriver on a real TabletopEnv: IK convergence, limits, stale targets, jog, latency."""

from __future__ import annotations

import numpy as np

from app.runtime.teleop import TeleopDriver
from scenes.env import TabletopEnv
from scenes.so100 import JOINT_RANGES_RAD, so100_limits


def _setup() -> tuple[TabletopEnv, TeleopDriver, np.ndarray, np.ndarray]:
    env = TabletopEnv()
    driver = TeleopDriver(env.model)
    env.step(driver.next_target(env))  # first tick: the driver holds and reads the TCP
    pos, wxyz = driver.tcp_pose()
    return env, driver, pos, wxyz


def _tick(env: TabletopEnv, driver: TeleopDriver, n: int) -> list[float]:
    """Step `n` ticks; the measured TCP distance to the target [m] after each."""
    errs = []
    for _ in range(n):
        env.step(driver.next_target(env))
        errs.append(driver.status().pos_err)
    return errs


def test_reachable_target_is_reached_and_error_falls() -> None:
    env, driver, pos, wxyz = _setup()
    target = pos + np.array([0.05, 0.04, 0.05])  # [m] a 8 cm move inside the workspace
    driver.set_target(target, wxyz)
    e0 = float(np.linalg.norm(env.tcp_pos() - target))
    errs = _tick(env, driver, 45)  # 1.5 s at 30 Hz
    final = float(np.linalg.norm(env.tcp_pos() - target))
    assert final < 4e-3, f"TCP {final * 1e3:.1f} mm from a reachable target after 45 ticks"
    assert errs[5] < 0.8 * e0 and errs[15] < 0.5 * e0  # it falls steadily
    assert all(b <= a + 1e-3 for a, b in zip(errs, errs[1:], strict=False))  # no overshoot


def test_unreachable_target_never_violates_limits() -> None:
    env, driver, pos, wxyz = _setup()
    lim = so100_limits()
    far = np.array([1.2, 0.4, 0.9])  # [m] far outside the reach of the arm
    driver.set_target(far, wxyz)
    d0 = float(np.linalg.norm(env.tcp_pos() - far))
    for _ in range(90):
        cmd = driver.next_target(env)
        assert cmd is not None
        assert np.all(cmd >= lim[:, 0] - 1e-9) and np.all(cmd <= lim[:, 1] + 1e-9)
        env.step(cmd)
        q = env.joints_rad()
        assert np.all(q >= JOINT_RANGES_RAD[:, 0] - 0.02) and np.all(
            q <= JOINT_RANGES_RAD[:, 1] + 0.02
        )
    assert np.linalg.norm(env.tcp_pos() - far) < d0 - 0.05  # approached as closely as it can


def test_drag_end_drops_the_target_once_reached() -> None:
    env, driver, pos, wxyz = _setup()
    driver.set_target(pos + np.array([0.0, 0.03, 0.02]), wxyz)
    driver.end_drag()
    _tick(env, driver, 60)
    assert not driver.status().following  # arrived: the target was dropped
    held = driver.next_target(env)
    _tick(env, driver, 10)
    np.testing.assert_allclose(driver.next_target(env), held, atol=1e-9)  # holds still


def test_unreachable_target_is_dropped_after_drag_end() -> None:
    env, driver, _, wxyz = _setup()
    driver.set_target(np.array([1.2, 0.4, 0.9]), wxyz)
    driver.end_drag()
    _tick(env, driver, 150)
    assert not driver.status().following  # stalled at the limits: no stale target left


def test_release_snaps_target_to_current_pose() -> None:
    """What a browser disconnect does: the arm stops following the target at once."""
    env, driver, pos, wxyz = _setup()
    driver.set_target(pos + np.array([0.06, 0.0, 0.06]), wxyz)
    _tick(env, driver, 4)  # mid-move
    driver.release()
    cmd = driver.next_target(env)
    np.testing.assert_allclose(cmd[:5], env.joints()[:5], atol=1e-6)  # target := measured pose
    env.step(cmd)
    tcp = env.tcp_pos()
    _tick(env, driver, 30)
    assert not driver.status().following
    assert np.linalg.norm(env.tcp_pos() - tcp) < 0.01  # it stayed (no stale target)


def test_jog_and_gripper() -> None:
    env, driver, pos, _ = _setup()
    driver.jog(np.array([0.0, 0.0, 0.02]))
    driver.set_gripper(0.0)
    _tick(env, driver, 45)
    assert abs(env.tcp_pos()[2] - (pos[2] + 0.02)) < 4e-3
    assert driver.next_target(env)[5] == 0.0
    assert env.joints()[5] < 15.0  # the jaw closed


def test_target_reaches_the_command_on_the_next_tick() -> None:
    env, driver, pos, wxyz = _setup()
    before = driver.next_target(env)
    env.step(before)
    seq = driver.set_target(pos + np.array([0.03, 0.0, 0.0]), wxyz)
    started = driver.ticks_run
    cmd = driver.next_target(env)
    assert driver.status().applied_seq == seq and driver.status().applied_tick == started + 1
    assert np.max(np.abs(cmd - before)) > 0.5  # [deg] the command moved at once


def test_take_over_and_hand_back(playground) -> None:
    """Take over stops a running policy and drives by hand; Hand back re-runs the instruction."""
    app = playground
    app.panel.text.value = "put the red cube in the bin"
    app.panel._submit(None)  # what Enter / Run does
    assert app.sim.driver is app.runtime.driver and app.runtime.status().state != "idle"
    app.teleop_panel.take_over()
    assert app.sim.driver is app.teleop
    assert app.runtime.status().state != "running"
    app.teleop_panel.hand_back()
    assert app.sim.driver is app.runtime.driver
    assert app.runtime.status().instruction == "put the red cube in the bin"
    assert "Policy has control" in app.teleop_panel.message.content
