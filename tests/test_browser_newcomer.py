"""The first ten minutes of a newcomer, in the real Viser client (Debian Chromium): the jog keys
move the gripper without flying the viewer's camera, the view opens on the workspace and Reset
view returns to it, the status line counts the connected page, notifications are plain text,
and a saved episode appears in the Finetune datasets without a click."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from app.runtime.sim_thread import SimEvent
from app.ui.framing import WORKSPACE_EYE
from app.ui.panels.teleop import JOG_KEYS, VISER_CAMERA_KEYS
from app.ui.playground import Playground
from tests.browser import browser_page, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.usefixtures("chromium")]


def _camera(page) -> np.ndarray:
    """The client's three.js camera position (three.js world frame, y up) [m]."""
    return np.array(page.evaluate("() => window.__viserMutable.camera.position.toArray()"))


def _tcp(app: Playground) -> np.ndarray:
    return np.asarray(app.teleop_panel.fk.pose(app.sim.latest().qpos)[0])  # (3,) [m]


def test_the_jog_keys_move_the_gripper_and_leave_the_camera_alone(playground: Playground) -> None:
    assert not {key for _, key, _ in JOG_KEYS} & VISER_CAMERA_KEYS
    with browser_page(playground.url) as page:
        wait_until(lambda: page.evaluate("() => !!window.__viserMutable?.camera"), 60, "camera")
        page.mouse.click(300, 400)  # focus the 3D view, as a person would
        playground.teleop_panel.take_over()
        start_cam, start_tcp = _camera(page), _tcp(playground)
        for _ in range(5):
            page.keyboard.press("r")  # jog up
            time.sleep(0.3)
        wait_until(lambda: _tcp(playground)[2] > start_tcp[2] + 0.01, 30, "the gripper to rise")
        assert np.linalg.norm(_camera(page) - start_cam) < 1e-3  # the view did not fly away
        page.keyboard.down("w")  # positive control: viser's own camera key does move it
        time.sleep(1.0)
        page.keyboard.up("w")
        assert np.linalg.norm(_camera(page) - start_cam) > 1e-3


def test_the_view_opens_on_the_workspace_and_reset_view_returns(playground: Playground) -> None:
    eye = np.array(WORKSPACE_EYE)
    three = np.array([-eye[1], eye[2], -eye[0]])  # z-up world -> the client's y-up frame
    with browser_page(playground.url) as page:
        wait_until(lambda: np.linalg.norm(_camera(page) - three) < 0.02, 60, "the framing")
        page.mouse.move(500, 400)
        page.mouse.wheel(0, 2000)  # zoom far out
        wait_until(lambda: np.linalg.norm(_camera(page) - three) > 0.1, 30, "the zoom")
        page.get_by_role("button", name="Reset view").click()
        wait_until(lambda: np.linalg.norm(_camera(page) - three) < 0.02, 30, "Reset view")


def test_status_counts_the_page_and_toasts_are_plain_text(playground: Playground) -> None:
    with browser_page(playground.url) as page:
        wait_until(lambda: "browsers 1" in page.inner_text("body"), 15, "the page counted")
        playground.notify(SimEvent("info", "**Saved** episode 0 to `demos`"))
        wait_until(lambda: "Saved episode 0 to demos" in page.inner_text("body"), 30, "the toast")
        assert "**Saved**" not in page.inner_text("body")


def test_a_saved_episode_appears_in_the_finetune_datasets(
    playground: Playground, tmp_path: Path
) -> None:
    app = playground
    app.recorder.max_frames = 15  # a short save on 2 shared cores
    with browser_page(app.url) as page:
        app.teleop_panel.take_over()
        app.record_panel.task.value = "put the red cube in the bin"
        app.record_panel.start()
        wait_until(lambda: app.recorder.frames >= 10, 30, "frames")
        app.record_panel.stop()
        app.record_panel.dataset.value = "newcomer"
        app.record_panel.save()
        seen: list[str] = []

        def progress() -> bool:
            seen.append(app.record_panel.message.content)
            return app.recorder.job is not None and app.recorder.job.done.is_set()

        wait_until(progress, 300, "the save")
        assert any("rendering" in m and "frames" in m for m in seen)  # the phase was shown
        wait_until(lambda: "newcomer (1 ep)" in page.inner_text("body"), 30, "the dataset box")


def plot_sizes(page, titles: tuple[str, ...]) -> dict[str, list[float]]:
    """Title -> [width, height] [px] of each uPlot canvas with one of `titles` on the page."""
    return page.evaluate(
        "(titles) => Object.fromEntries([...document.querySelectorAll('.uplot')]"
        ".map(u => [u.querySelector('.u-title')?.textContent ?? '', u.querySelector('canvas')])"
        ".filter(([t, c]) => c && titles.some(x => t.startsWith(x)))"
        ".map(([t, c]) => { const r = c.getBoundingClientRect();"
        " return [t, [r.width, r.height]]; }))",
        list(titles),
    )


def test_the_queue_plot_has_its_size_at_first_paint(playground: Playground) -> None:
    """The plots of the folders open at first load (a plot in a closed folder is sized when
    the folder opens: the open-loop check's test looks at that one)."""
    open_at_load = ("queue and inference latency", "training loss and in-sim success")
    with browser_page(playground.url) as page:
        page.wait_for_selector(".uplot canvas", timeout=60_000)
        wait_until(lambda: len(plot_sizes(page, open_at_load)) == 2, 60, "both plots")
        sizes = plot_sizes(page, open_at_load)
        assert all(w > 200 and h > 80 for w, h in sizes.values()), sizes  # not a thin column


@pytest.mark.slow
def test_the_open_loop_check_is_clicked_and_shows_its_errors_and_plot(
    playground: Playground,
) -> None:
    """The Policy folder's Open-loop check, clicked in the real client: the tiny SmolVLA on a
    recorded dataset; the page shows the normalised error per joint and the plot redraws."""
    from tests.test_train_offline import write_dataset

    app = playground
    write_dataset(app.config.data_dir, "demos", episodes=2, ticks=12)
    app.finetune_panel.refresh()
    app.finetune_panel.policy.value = "tiny (random SmolVLA)"
    with browser_page(app.url, 1400, 1300) as page:
        wait_until(lambda: "demos (2 ep)" in page.inner_text("body"), 60, "the dataset listed")
        page.get_by_text("Open-loop check", exact=True).first.click()  # open its folder
        page.get_by_role("button", name="Open-loop check").click()
        wait_until(lambda: "normalised error" in page.inner_text("body"), 300, "the result")
        body = page.inner_text("body")
        assert "on demos, 0 steps ahead" in body and "over 6 frames" in body, body[-600:]
        assert all(name in body for name in ("shoulder_pan.pos", "gripper.pos"))
        wait_until(
            lambda: page.locator(".u-title", has_text="shoulder_pan.pos [deg]: error").count(),
            30,
            "the plot titled with the joint",
        )
        sizes = plot_sizes(page, ("shoulder_pan.pos",))
        assert len(sizes) == 1 and all(w > 200 and h > 80 for w, h in sizes.values()), sizes
