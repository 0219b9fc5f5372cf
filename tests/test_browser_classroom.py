"""A classroom in two real browsers: roles on (a teacher passcode on loopback), a spectator is
refused with a message, control is requested and handed over, the teacher unlocks with the
passcode (a wrong one is refused), ends a turn, an idle driver loses the seat, a closed tab
releases it, and both browsers see the same arm move."""

from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path

import numpy as np
import pytest

from app.ui.playground import Playground
from tests.browser import (
    browser_pages,
    close_notifications,
    gui_input,
    node_world_position,
    wait_until,
)

pytestmark = [pytest.mark.browser, pytest.mark.usefixtures("chromium")]
PASSCODE = "4321"
JAW = "/world/so100.Fixed_Jaw"


def me(page) -> tuple[int, str] | None:
    """(browser id, role) from the page's own Control folder."""
    m = re.search(r"You: browser (\d+), (\w+)", page.inner_text("body"))
    return (int(m[1]), m[2]) if m else None


def body(page) -> str:
    return page.inner_text("body")


def click(page, name: str) -> None:
    page.get_by_role("button", name=name, exact=True).click(force=True)


def test_roles_in_two_browsers(classroom: Playground, artifacts: Path) -> None:
    app, url = classroom, f"http://127.0.0.1:{classroom.port}"
    with browser_pages(url, 2) as (a, b):
        ida, role_a = wait_until(lambda: me(a), 60, "browser A's Control folder")
        idb, _ = wait_until(lambda: me(b), 60, "browser B's Control folder")
        assert role_a == "spectator" and ida != idb

        # a spectator's instruction and button presses change nothing, with a message
        seed = app.env.seed
        gui_input(a, "Instruction").fill("put the red cube in the bin")
        a.keyboard.press("Enter")
        wait_until(lambda: "You are watching" in body(a), 30, "the spectator's refusal")
        click(a, "Reset")
        wait_until(lambda: "Only the teacher" in body(a), 30, "the refused reset")
        time.sleep(1.0)
        assert app.sim.driver is not app.runtime.driver and app.env.seed == seed

        # A requests control; B sees who drives
        click(a, "Request control")
        wait_until(lambda: app.access.driver == ida, 30, "A to get the seat")
        wait_until(lambda: f"driving now: browser {ida}" in body(b), 30, "B to see A driving")

        # A runs an instruction; both browsers see the same arm move
        start = [
            np.array(wait_until(lambda p=p: node_world_position(p, JAW), 30, "jaw")) for p in (a, b)
        ]
        gui_input(a, "Instruction").fill("sort the cubes by colour")
        a.keyboard.press("Enter")
        wait_until(lambda: app.sim.driver is app.runtime.driver, 30, "the run to start")
        for page, p0 in zip((a, b), start, strict=True):
            wait_until(
                lambda page=page, p0=p0: (
                    np.linalg.norm(np.array(node_world_position(page, JAW)) - p0) > 0.02
                ),
                90,
                "the arm to move in both browsers",
            )
        close_notifications(b)
        b.screenshot(path=str(artifacts / "classroom_spectator.png"))

        # B (watching) cannot stop A's run
        click(b, "Stop")
        wait_until(lambda: f"browser {ida} is driving" in body(b), 30, "B's refusal")
        assert app.runtime.status().state != "idle"  # not stopped: running or done

        # A hands over to B
        gui_input(a, "Hand over to").click(force=True)
        a.get_by_role("option", name=f"browser {idb}").click(force=True)
        click(a, "Hand over")
        wait_until(lambda: app.access.driver == idb, 30, "the hand-over to B")
        wait_until(
            lambda: "driving now: **you**" in body(b) or "driving now: you" in body(b),
            30,
            "B to see it drives",
        )

        # the teacher passcode: a wrong one is refused, the right one unlocks
        gui_input(a, "Teacher passcode").fill("0000")
        click(a, "Unlock teacher")
        wait_until(lambda: "Wrong passcode" in body(a), 30, "the wrong passcode refused")
        assert me(a) == (ida, "spectator")
        time.sleep(2.5)  # the back-off after one wrong try is 2 s
        gui_input(a, "Teacher passcode").fill(PASSCODE)
        click(a, "Unlock teacher")
        wait_until(lambda: me(a) == (ida, "teacher"), 30, "A to become the teacher")

        # the teacher ends B's turn
        click(a, "End driver's turn")
        wait_until(lambda: app.access.driver is None, 30, "B's turn to end")

        # an idle driver loses the seat
        click(b, "Request control")
        wait_until(lambda: app.access.driver == idb, 30, "B to drive again")
        config = app.access.config
        app.access.config = dataclasses.replace(config, idle_timeout_s=1.0)
        wait_until(lambda: "driving now: nobody" in body(b), 30, "the idle seat freed")
        app.access.config = config

        # closing the driver's tab releases the seat
        click(b, "Request control")
        wait_until(lambda: app.access.driver == idb, 30, "B to drive once more")
        b.context.close()
        wait_until(lambda: app.access.driver is None, 30, "the seat released on disconnect")
        wait_until(lambda: "driving now: nobody" in body(a), 30, "A to see nobody driving")
