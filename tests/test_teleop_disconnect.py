"""Disconnects over viser's real protocol: a browser that leaves while another drags the gizmo
changes nothing; the dragging browser leaving drops its target at once; a stalled browser does
not slow the others."""

from __future__ import annotations

import threading
import time

import numpy as np

from app.ui.panels.teleop import GIZMO
from app.ui.playground import Playground
from tests.browser import wait_until as _wait
from tests.support.headless_client import ClientPlan, GizmoDrag, HeadlessClients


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


def test_a_stalled_browser_does_not_slow_the_others(playground: Playground) -> None:
    """One tab stops reading its socket (frozen, or on a slow link): the others keep their rate,
    because viser sends each browser the newest state at the pace it reads."""
    app = playground
    home = app.sim.latest().target
    moving = threading.Event()

    def sweep() -> None:  # keep the arm moving, so every tick has new poses to stream
        t0 = time.perf_counter()
        while not moving.is_set():
            target = home.copy()
            target[0] += 20.0 * np.sin(2.0 * np.pi * (time.perf_counter() - t0) / 3.0)  # [deg]
            app.joints.set(target)
            time.sleep(0.02)

    sweeper = threading.Thread(target=sweep, daemon=True)
    sweeper.start()
    clients = HeadlessClients(app.port, 2, plans=[ClientPlan(stall=(1e6, 1e6 - 5.0))])
    try:
        assert clients.wait_first_frames()
        stalled, normal = clients.stats
        time.sleep(1.0)
        f0, t0 = normal.frames, time.perf_counter()
        time.sleep(3.0)  # both read (the stall starts 5 s after connecting)
        before = (normal.frames - f0) / (time.perf_counter() - t0)  # [frames/s]
        _wait(lambda: stalled.stalled, 10, "the stall to begin")
        s1, f1, t1 = stalled.frames, normal.frames, time.perf_counter()
        time.sleep(5.0)
        during = (normal.frames - f1) / (time.perf_counter() - t1)
        assert stalled.frames == s1  # it really read nothing
        assert before > 5.0 and during > 0.6 * before, (before, during)
        assert not normal.errors and not stalled.errors
    finally:
        moving.set()
        clients.close()


def test_a_spectators_drag_moves_nothing(tmp_path) -> None:
    """Roles on, teleop active: a watching browser's gizmo drag (start, updates, end) never
    becomes a target, not even its drop pose."""
    from app.ui.playground import ServeConfig

    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", teacher_passcode="4321"))
    app.start()
    try:
        app.teleop_panel.take_over()  # teleop drives: any accepted target would move the arm
        time.sleep(0.5)
        pos, wxyz = app.teleop_panel.fk.pose(app.sim.latest().qpos)
        away = (float(pos[0]), float(pos[1]) + 0.05, float(pos[2]))
        drag = GizmoDrag(
            GIZMO, away, tuple(map(float, wxyz)), offset_s=0.0, drag_s=2.0, rate_hz=100.0
        )  # the drop pose arrives 10 ms before the end, before the gizmo is put back
        spectator = HeadlessClients(app.port, 1, plans=[ClientPlan(drag=drag)])
        try:
            assert spectator.wait_first_frames()
            time.sleep(4.0)  # the drag, its end, and then some
        finally:
            spectator.close()
        moved = np.linalg.norm(app.teleop_panel.fk.pose(app.sim.latest().qpos)[0] - pos)
        assert app.teleop_panel.drags == 0 and moved < 0.005, moved  # [m]
    finally:
        app.stop()
