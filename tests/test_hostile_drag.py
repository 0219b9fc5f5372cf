"""A gizmo drag cannot outlive its seat: over viser's real protocol, a driver drags the teleop
gizmo, then loses the seat (handed over, ended by the teacher); the drag is dropped at once,
the arm holds, and the old driver's further drag updates are refused before viser stores them.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.ui.panels.teleop import GIZMO
from app.ui.playground import Playground
from tests.support.wire_client import WireClient, wait_for

PASSCODE = "4321-drag"


def connect(app: Playground) -> tuple[WireClient, int]:
    before = set(app.server.get_clients())
    client = WireClient(app.port, keep=False)
    (cid,) = wait_for(lambda: set(app.server.get_clients()) - before, "the browser", 60)
    wait_for(lambda: cid in app.control._views, "its Control folder", 30)
    return client, cid


def drag_to(client: WireClient, pos: np.ndarray, wxyz: np.ndarray) -> None:
    client.gizmo("Update", GIZMO, position=[float(x) for x in pos], wxyz=[float(q) for q in wxyz])


@pytest.mark.parametrize("how", ["hand_over", "end_turn"])
def test_a_drag_that_outlives_its_seat_is_dropped(classroom: Playground, how: str) -> None:
    app, panel = classroom, classroom.teleop_panel
    driver, driver_id = connect(app)
    other, other_id = connect(app)
    assert app.access.request_control(driver_id)
    pos, wxyz = panel.fk.pose(app.sim.latest().qpos)
    driver.gizmo("DragStart", GIZMO)
    target = pos + np.array([0.0, 0.04, 0.03])  # [m]
    drag_to(driver, target, wxyz)
    wait_for(lambda: panel.dragging and app.teleop.status().following, "the drag to steer", 30)
    wait_for(lambda: np.linalg.norm(app.sim.latest().tcp - pos) > 0.01, "the arm to follow", 30)
    rejected = app.inbound.rejections["rights"]

    if how == "hand_over":  # the driver hands over mid-drag
        app.access.hand_over(driver_id, other_id)
    else:  # the teacher ends the turn
        assert app.access.unlock_teacher(other_id, PASSCODE)
        app.access.end_turn(other_id)
    wait_for(lambda: not panel.dragging, "the drag to be dropped", 5)
    assert panel.drops == 1
    wait_for(lambda: not app.teleop.status().following, "the target to be dropped", 5)

    # the old driver keeps dragging: refused before viser stores the pose, the arm holds
    time.sleep(0.5)
    held = app.sim.latest().tcp.copy()
    far = target + np.array([0.0, -0.1, 0.0])
    for _ in range(20):
        drag_to(driver, far, wxyz)
        time.sleep(0.02)
    wait_for(lambda: app.inbound.rejections["rights"] >= rejected + 20, "the refusals to count", 10)
    time.sleep(1.0)
    assert not panel.dragging and not app.teleop.status().following
    assert np.linalg.norm(app.sim.latest().tcp - held) < 0.01  # [m] it held
    assert np.linalg.norm(np.asarray(panel.gizmo.position) - far) > 0.05  # never stored
    driver.gizmo("DragEnd", GIZMO)
    for c in (driver, other):
        c.close()


def test_a_drag_by_a_browser_that_leaves_ends_with_it(classroom: Playground) -> None:
    """The drag's browser closes its tab mid-drag: dropped, and its state freed."""
    app, panel = classroom, classroom.teleop_panel
    driver, driver_id = connect(app)
    assert app.access.request_control(driver_id)
    pos, wxyz = panel.fk.pose(app.sim.latest().qpos)
    driver.gizmo("DragStart", GIZMO)
    drag_to(driver, pos + np.array([0.0, 0.03, 0.02]), wxyz)
    wait_for(lambda: panel.dragging, "the drag", 30)
    driver.close()
    wait_for(lambda: not panel.dragging, "the drag to end with its browser", 10)
    wait_for(lambda: not app.teleop.status().following, "the target dropped", 10)
    wait_for(lambda: driver_id not in app.gate.tracked_clients(), "its state freed", 10)
    assert app.access.driver is None
