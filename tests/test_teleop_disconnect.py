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
    """Roles on, teleop active: a watching browser's gizmo drag (start, updates, end) reaches
    the server, which tells that browser why and never makes it a target, not even its drop
    pose. Positive control: once the same browser holds the seat, its next drag moves the arm."""
    from app.ui.playground import ServeConfig

    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", teacher_passcode="4321"))
    app.start()
    try:
        panel, teleop = app.teleop_panel, app.teleop
        panel.take_over()  # teleop drives: any accepted target would move the arm
        ticks = teleop.ticks_run
        _wait(lambda: teleop.ticks_run > ticks + 5, 30, "the teleop driver to hold the arm")
        pos, wxyz = panel.fk.pose(app.sim.latest().qpos)
        events: list[tuple[str, int | None, np.ndarray]] = []  # as the server received them

        async def seen(event) -> None:
            events.append((event.phase, event.client_id, np.array(event.target.position)))

        panel.gizmo.on_update(seen)
        told: list[tuple[int | None, str]] = []  # the notices the gate sends to browsers
        tell = app.gate.tell

        def spy(client_id: int | None, text: str, title: str = "Not allowed") -> None:
            told.append((client_id, text))
            tell(client_id, text, title)

        app.gate.tell = spy  # type: ignore[method-assign]
        away = (float(pos[0]), float(pos[1]) + 0.05, float(pos[2]))
        # drags of 2 s every 8 s; the drop pose arrives 10 ms before the end, before the
        # refresh loop puts the gizmo back
        w = tuple(map(float, wxyz))
        drag = GizmoDrag(GIZMO, away, w, offset_s=0.0, drag_s=2.0, period_s=8.0, rate_hz=100.0)
        spectator = HeadlessClients(app.port, 1, plans=[ClientPlan(drag=drag)])

        def moved() -> float:  # [m] of the TCP since the drag began
            return float(np.linalg.norm(panel.fk.pose(app.sim.latest().qpos)[0] - pos))

        def phases() -> list[str]:
            return [phase for phase, _, _ in events]

        try:
            # the rights are checked before viser sees a message: the spectator's drag is
            # refused at the inbound filter (counted there) and never reaches the gizmo
            _wait(lambda: app.inbound.rejections["rights"] >= 20, 60, "the drag to be refused")
            ticks = teleop.ticks_run
            _wait(lambda: teleop.ticks_run > ticks + 15, 30, "the ticks after the drop pose")
            assert phases() == []  # no drag phase got past the filter
            watching = "You are watching; nobody is driving. Press 'Request control' first."
            clients = {c for c, text in told if text == watching}
            assert len(clients) == 1, told  # that browser was told why
            (client,) = clients
            assert panel.drags == 0 and teleop.status().applied_seq == 0  # no target, ever
            assert moved() < 0.005, moved()  # [m]
            # positive control: the same browser with the seat; its next drag starts at 8 s
            assert app.access.request_control(client)
            _wait(lambda: panel.drags == 1, 60, "the driver's drag to start")
            _wait(lambda: moved() > 0.01, 30, "the arm to follow the driver's drag")
            assert teleop.status().applied_seq > 0
        finally:
            spectator.close()
        assert not spectator.stats[0].errors
    finally:
        app.stop()
