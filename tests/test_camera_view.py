"""The Cameras panel: while a camera policy runs it shows the frames the policy was given, and
the feed stops rendering the same scene a second time (the cores go to inference); with no
browser connected the feed renders nothing."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from app.ui.playground import Playground, ServeConfig
from tests.browser import wait_until
from tests.support.headless_client import HeadlessClients


def test_the_camera_panel_shows_the_policys_own_frames_while_it_runs(tmp_path: Path) -> None:
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", policy="tiny"))
    shown: list[np.ndarray] = []
    show = app.cameras.on_frame
    app.cameras.on_frame = lambda images: (shown.append(images["top"]), show(images))
    app.start()
    clients = HeadlessClients(app.port, n=1)  # someone watching: the feed renders when idle
    try:
        assert clients.wait_first_frames() and not clients.stats[0].errors, clients.stats[0].errors
        # the fast path's warm-up over (serving, or stock on a CPU that cannot run it)
        assert app.runtime.policy.fast.done.wait(timeout=300), app.runtime.policy.speed_status()
        wait_until(lambda: app.cameras.frames > 0, 60, "the feed's own first frame (idle)")
        app.panel._submit(None)  # the Run button, as the local user
        wait_until(lambda: app.cameras.shown >= 3, 120, "three of the policy's frames shown")
        own, passed, t0 = app.cameras.frames, app.cameras.shown, time.monotonic()
        wait_until(lambda: app.cameras.shown >= passed + 6, 180, "six more of the policy's frames")
        assert app.runtime.status().state == "running"
        own_rate = (app.cameras.frames - own) / (time.monotonic() - t0)  # [Hz]; 4 if not paused
        assert app.cameras.frames - own <= 1, own_rate
        top = shown[-1]
        assert top.shape == (256, 256, 3) and top.std() > 0  # a rendered scene, not a blank

        app.runtime.stop()
        wait_until(lambda: app.cameras.frames > own + 2, 30, "the feed rendering again after Stop")
    finally:
        clients.close()
        app.stop()


def test_the_feed_renders_only_while_a_browser_is_connected(tmp_path: Path) -> None:
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data"))
    answers: list[bool] = []  # what the feed's loop was told, in order (one thread asks)
    watched = app.cameras.watched
    assert watched is not None
    app.cameras.watched = lambda: (answers.append(w := watched()), w)[1]

    def asked_unwatched(since: int, times: int) -> bool:
        return answers[since:].count(False) >= times

    app.start()
    try:
        wait_until(lambda: asked_unwatched(0, 4), 60, "the feed's loop asking 4 times")
        assert app.cameras.frames == 0  # nobody connected: no frame rendered
        clients = HeadlessClients(app.port, n=1)
        try:
            assert clients.wait_first_frames() and not clients.stats[0].errors, clients.stats
            wait_until(lambda: app.cameras.frames >= 2, 60, "frames once a browser is connected")
        finally:
            clients.close()
        wait_until(lambda: not app.server.get_clients(), 10, "the browser gone")
        # the loop asks, then renders: once it was told "unwatched", no render is in flight
        n = len(answers)
        wait_until(lambda: asked_unwatched(n, 1), 30, "the loop noticing the browser gone")
        gone, n = app.cameras.frames, len(answers)
        wait_until(lambda: asked_unwatched(n, 4), 30, "the loop asking 4 more times")
        assert app.cameras.frames == gone
    finally:
        app.stop()
