"""`JointPath`: constant-speed timing that a replan from a later point continues unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from policy.expert.trajectory import JointPath, PathTiming
from scenes.tabletop import CONTROL_HZ

A = np.zeros(6)
B = np.array([0.8, -0.4, 0.2, 0.0, 0.0, 0.0])  # (6,) [rad]: joint 0 moves furthest
C = np.array([0.8, -0.4, 0.2, 0.0, 0.0, 1.2])  # then the jaw alone


def _path(q0: np.ndarray) -> JointPath:
    path = JointPath(q0)
    path.move(B)
    path.move(C)
    return path


def test_cruise_speed_from_the_first_tick() -> None:
    rows = _path(A).ticks(5)  # (5, 6)
    step = np.diff(np.vstack([A, rows]), axis=0)[:, 0]  # joint 0, per tick [rad]
    np.testing.assert_allclose(step, PathTiming().arm_speed / CONTROL_HZ)  # no ease-in


@pytest.mark.parametrize("k", [3, 10, 17])
def test_a_replan_from_a_later_point_continues_the_motion(k: int) -> None:
    full = _path(A).ticks(60)
    again = _path(full[k - 1]).ticks(60 - k)  # start where tick k-1 left the arm
    np.testing.assert_allclose(again, full[k:], atol=1e-9)


def test_ends_at_the_last_waypoint_and_holds() -> None:
    path = _path(A)
    n = round(path.duration_s * CONTROL_HZ)
    rows = path.ticks(n + 5)
    np.testing.assert_allclose(rows[n - 1 :], np.repeat(C[None], 6, axis=0))
    assert np.all(np.diff(rows[:n, 0]) >= 0)  # monotone, decelerating into B
    assert path.duration_s > (0.8 / 1.6 + 1.2 / 1.5)  # the stops cost some time


def test_hold_counts_ticks() -> None:
    path = JointPath(A)
    path.hold(7)
    assert round(path.duration_s * CONTROL_HZ) == 7
    np.testing.assert_allclose(path.ticks(3), np.zeros((3, 6)))
