"""The real Viser client in Debian Chromium: the arm is in the scene, moves when commanded,
and an instruction fills the queue gauge and draws the planned path."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from app.ui.playground import Playground
from tests.browser import (
    browser_page,
    close_notifications,
    gui_input,
    gui_slider,
    node_visible,
    node_world_position,
    scene_node_names,
)
from tests.browser import wait_until as _wait

pytestmark = [pytest.mark.browser, pytest.mark.usefixtures("chromium")]

ARM_NODES = [
    "/world/so100.base",
    "/world/so100.Upper_Arm",
    "/world/so100.Lower_Arm",
    "/world/so100.Fixed_Jaw",
    "/world/so100.Moving_Jaw",
]


def test_arm_in_scene_moves_on_slider(playground: Playground, artifacts: Path) -> None:
    with browser_page(f"http://127.0.0.1:{playground.port}", 1100, 800) as page:
        names = _wait(
            lambda: (n := scene_node_names(page)) and all(a in n for a in ARM_NODES) and n,
            30,
            "the arm's bodies in the scene tree",
        )
        assert "/world/cube_red" in names and "/world/bin" in names
        jaw = "/world/so100.Fixed_Jaw"
        start = np.array(_wait(lambda: node_world_position(page, jaw), 30, "the jaw mounted"))

        page.get_by_text("Joints", exact=True).click(force=True)  # expand the folder
        slider = gui_slider(page, "shoulder_pan")
        slider.focus()
        page.keyboard.press("End")  # shoulder_pan to its upper limit

        moved = _wait(
            lambda: np.linalg.norm(np.array(node_world_position(page, jaw)) - start) > 0.02,
            60,
            "the gripper to move in the browser",
        )
        assert moved
        assert playground.sim.latest().joints[0] > 10.0  # [deg] the sim followed the slider
        close_notifications(page)
        page.screenshot(path=str(artifacts / "browser_arm.png"))


def test_instruction_fills_gauge_and_draws_path(playground: Playground, artifacts: Path) -> None:
    playground.runtime.set_latency(1.2)  # slow chunks: the run lasts, the queue refills
    with browser_page(f"http://127.0.0.1:{playground.port}", 1100, 800) as page:
        box = gui_input(page, "Instruction")
        box.fill("Sort the blocks by colour, please")
        page.keyboard.press("Enter")  # the input has focus after fill()
        _wait(lambda: "Running:" in page.inner_text("body"), 20, "the run to start")

        seen: set[str] = set()

        def gauge_and_path() -> bool:
            m = re.search(r"action queue (\d+) / 50", page.inner_text("body"))
            if m and int(m[1]) > 0:
                seen.add("gauge")
            if node_visible(page, "/plan/queued"):
                seen.add("path")
            return seen == {"gauge", "path"}

        _wait(gauge_and_path, 90, f"the queue gauge and the planned path (saw {seen})")
        text = page.inner_text("body")
        chunks = int(re.search(r"chunks received (\d+)", text)[1])
        assert chunks >= 1
        close_notifications(page)
        page.screenshot(path=str(artifacts / "browser_instruction.png"))

        box.fill("dance for me")
        page.keyboard.press("Enter")
        _wait(lambda: "Not run:" in page.inner_text("body"), 20, "the refusal")
        assert "I can" in page.inner_text("body")
