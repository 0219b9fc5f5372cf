"""Disconnects over viser's real protocol: a browser that leaves while another drags the gizmo
changes nothing; the dragging browser leaving drops its target at once."""

from __future__ import annotations

import time

from app.headless_client import ClientPlan, GizmoDrag, HeadlessClients
from app.playground import Playground
from app.teleop_panel import GIZMO


def _wait(predicate, timeout_s: float, what: str) -> None:
    end = time.time() + timeout_s
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_only_the_dragging_browser_leaving_drops_the_target(playground: Playground) -> None:
    app = playground
    pos, wxyz = app.teleop_panel.fk.pose(app.sim.latest().qpos)
    drag = GizmoDrag(
        GIZMO,
        tuple(map(float, pos)),
        tuple(map(float, wxyz)),
        offset_s=0.0,
        drag_s=1e6,
        period_s=1e6,
    )
    dragger = HeadlessClients(app.port, 1, plans=[ClientPlan(drag=drag)])
    try:
        _wait(lambda: app.teleop_panel.dragging, 60, "the headless drag to start")
        _wait(lambda: app.teleop.status().following, 10, "the arm to follow the gizmo")
        watcher = HeadlessClients(app.port, 1)
        assert watcher.wait_first_frames()
        _wait(lambda: len(app.server.get_clients()) == 2, 30, "both browsers connected")
        watcher.close()
        _wait(lambda: len(app.server.get_clients()) == 1, 30, "the watcher gone")
        time.sleep(0.5)
        assert app.teleop_panel.dragging and app.teleop.status().following  # drag goes on
    finally:
        dragger.close()
    _wait(lambda: not app.teleop_panel.dragging, 30, "the drag to end with its browser")
    _wait(lambda: not app.teleop.status().following, 10, "the stale target dropped")
    assert not dragger.stats[0].errors
