"""The app starts on a free loopback port, serves the page, and keeps its tick with clients."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np

from app.cli.serve import _port_busy
from app.ui.playground import Playground, ServeConfig
from tests.support.headless_client import HeadlessClients


def _get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read().decode()


def test_serves_the_viser_page_on_loopback(playground: Playground) -> None:
    assert playground.server.get_host() == "127.0.0.1"
    html = _get(f"http://127.0.0.1:{playground.port}/")
    assert "<html" in html.lower()
    assert playground.url == f"http://localhost:{playground.port}"


def test_sim_keeps_ticking_while_clients_are_connected(playground: Playground) -> None:
    clients = HeadlessClients(playground.port, n=2)
    try:
        assert clients.wait_first_frames(), [s.errors for s in clients.stats]
        before = playground.sim.stats()
        t_before = playground.sim.latest().time
        time.sleep(2.0)
        after = playground.sim.stats()
        assert after.ticks > before.ticks + 10, "the control tick stopped"
        assert playground.sim.latest().time > t_before, "sim time did not advance"
        assert len(playground.server.get_clients()) == 2
        assert "browsers** 2" in playground.status_text()
        assert all(s.frames > 10 and not s.errors for s in clients.stats), clients.stats
    finally:
        clients.close()


def test_commanded_joint_reaches_the_streamed_pose(playground: Playground) -> None:
    jaw = playground.env.model.body("so100/Fixed_Jaw").id
    start = playground.sim.latest().xpos[jaw].copy()
    target = playground.sim.latest().joints.copy()
    target[0] += 40.0  # [deg] shoulder pan
    playground.joints.set(target)
    deadline = time.time() + 10
    while time.time() < deadline:
        if np.linalg.norm(playground.sim.latest().xpos[jaw] - start) > 0.05:
            break
        time.sleep(0.05)
    assert np.linalg.norm(playground.sim.latest().xpos[jaw] - start) > 0.05


def test_busy_port_moves_to_the_next_one_and_says_so(tmp_path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert _port_busy("127.0.0.1", port)
        app = Playground(ServeConfig(port=port, data_dir=tmp_path))
        try:
            assert app.port != port
        finally:
            app.server.stop()


def test_missing_opengl_gets_a_clear_message() -> None:
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = "osmesa"  # no OSMesa here: MuJoCo cannot load GL
    r = subprocess.run(
        [sys.executable, "-m", "app.cli.main", "serve", "--port", "0"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "OpenGL" in r.stderr and "MUJOCO_GL=egl" in r.stderr


def test_a_failing_push_does_not_stop_the_stream(playground: Playground) -> None:
    """viser's wake-up of its event loop is not thread-safe ("deque mutated during iteration"
    under 30 browsers): one failed push is logged and the next tick streams again."""
    streamer = playground.streamer
    push, failed = streamer.push, []

    def flaky_push() -> None:
        if not failed:
            failed.append(True)
            raise RuntimeError("deque mutated during iteration")
        push()

    streamer.push = flaky_push  # type: ignore[method-assign]
    n = streamer.pushes
    end = time.time() + 20
    while streamer.pushes < n + 10 and time.time() < end:
        time.sleep(0.05)
    assert failed and streamer.pushes >= n + 10  # it went on after the failure
