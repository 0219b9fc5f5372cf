"""Teleop and recording in the real Viser client (Debian Chromium): drag the gizmo with the
mouse and the gripper follows; record and save an episode from the buttons; a browser that
vanishes mid-drag leaves no stale target behind."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from app.ui.panels.teleop import GIZMO
from app.ui.playground import Playground
from policy.data.store import list_datasets
from tests.browser import (
    browser_page,
    close_notifications,
    gui_input,
    mesh_centers,
    node_world_position,
    project_to_screen,
)

pytestmark = [pytest.mark.browser, pytest.mark.usefixtures("chromium")]
JAW = "/world/so100.Fixed_Jaw"


def _wait(predicate, timeout_s: float, what: str):
    end = time.time() + timeout_s
    while time.time() < end:
        value = predicate()
        if value is not None and not (isinstance(value, (bool, np.bool_)) and not value):
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _arrow_drags(page) -> list[tuple[np.ndarray, tuple[float, float], tuple[float, float]]]:
    """(axis, screen start, screen end) of a 6 cm drag along each gizmo arrow (three.js world
    frame), the arrows best seen on screen first."""
    origin = np.array(_wait(lambda: node_world_position(page, GIZMO), 60, "the gizmo"))
    centers = np.array(mesh_centers(page, GIZMO)) - origin  # (n, 3)
    dist = np.linalg.norm(centers, axis=1)
    tips = centers[dist > 0.8 * dist.max()]  # the three arrow heads
    out = []
    for tip in tips:
        axis = tip / np.linalg.norm(tip)
        a = project_to_screen(page, origin + 0.07 * axis)
        b = project_to_screen(page, origin + 0.13 * axis)
        out.append((axis, a, b))
    return sorted(out, key=lambda o: -np.hypot(o[2][0] - o[1][0], o[2][1] - o[1][1]))


def _drag(page, a, b, release: bool = True, steps: int = 12) -> None:
    page.mouse.move(*a)
    page.mouse.down()
    for i in range(1, steps + 1):
        page.mouse.move(a[0] + (b[0] - a[0]) * i / steps, a[1] + (b[1] - a[1]) * i / steps)
        time.sleep(0.08)
    if release:
        page.mouse.up()


def test_drag_gizmo_then_record_and_save(playground: Playground, artifacts: Path) -> None:
    app = playground
    app.recorder.max_frames = 20  # keeps the save short on 2 shared cores
    with browser_page(f"http://127.0.0.1:{app.port}", 1100, 800) as page:
        close_notifications(page)
        jaw0 = np.array(_wait(lambda: node_world_position(page, JAW), 60, "the jaw"))
        tcp0 = app.sim.latest().tcp
        axis = np.zeros(3)
        for drag in _arrow_drags(page):  # the first arrow the mouse hits
            axis, a, b = drag
            _drag(page, a, b)
            if app.teleop_panel.drags > 0:
                break
        assert app.teleop_panel.drags > 0, "no gizmo arrow could be grabbed with the mouse"
        assert app.sim.driver is app.teleop  # the drag took over
        _wait(lambda: np.linalg.norm(app.sim.latest().tcp - tcp0) > 0.02, 30, "the sim to follow")

        def jaw_moved() -> np.ndarray | None:
            d = np.array(node_world_position(page, JAW)) - jaw0  # (3,) [m] three.js world
            return d if np.linalg.norm(d) > 0.02 else None

        moved = _wait(jaw_moved, 30, "the gripper to move in the browser")
        # toward the target: a 5-DoF arm keeps the fingers down, so it cannot follow every
        # arrow exactly (a tilted arrow moves it mostly horizontally)
        assert float(np.dot(moved, axis)) > 0.3 * np.linalg.norm(moved)
        close_notifications(page)
        page.screenshot(path=str(artifacts / "browser_teleop.png"))

        gui_input(page, "Task").fill("move the gripper to the side")
        gui_input(page, "Dataset").fill("browser_demo")
        page.keyboard.press("Tab")
        page.get_by_role("button", name="Start recording").click(force=True)
        _wait(lambda: app.recorder.frames >= 20, 60, "20 recorded frames")
        page.get_by_role("button", name="Stop recording").click(force=True)
        _wait(lambda: app.recorder.state == "stopped", 30, "the recording to stop")
        page.get_by_role("button", name="Save episode").click(force=True)
        _wait(lambda: "Saved" in page.inner_text("body"), 400, "the episode saved")
        (summary,) = list_datasets(app.config.data_dir)
        assert (summary.name, summary.episodes, summary.frames) == ("browser_demo", 1, 20)
        assert summary.tasks == ("move the gripper to the side",)
        _wait(lambda: "browser_demo" in page.inner_text("body"), 30, "the dataset list")

    # a browser that vanishes mid-drag: viser ends the drag, the target is dropped
    with browser_page(f"http://127.0.0.1:{app.port}", 1100, 800) as page:
        close_notifications(page)
        time.sleep(2.0)  # the gizmo is back at the TCP
        drags = app.teleop_panel.drags
        for _, a, b in _arrow_drags(page):
            _drag(page, a, b, release=False)
            if app.teleop_panel.drags > drags:
                break
            page.mouse.up()
        assert app.teleop_panel.dragging
    _wait(lambda: not app.teleop_panel.dragging, 30, "the drag to end on disconnect")
    _wait(lambda: not app.teleop.status().following, 10, "the stale target dropped")
