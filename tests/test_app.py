"""The app starts on a free loopback port, serves the page, and keeps its tick with clients."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.serve import _port_busy
from app.ui.playground import Playground
from tests.browser import wait_until as _wait
from tests.support.child_output import lines_until
from tests.support.headless_client import HeadlessClients

ROOT = Path(__file__).resolve().parents[1]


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
        ticks, t_before = playground.sim.stats().ticks, playground.sim.latest().time
        _wait(lambda: playground.sim.stats().ticks > ticks + 30, 30, "30 more control ticks")
        assert playground.sim.latest().time > t_before, "sim time did not advance"
        _wait(lambda: all(s.frames > 10 for s in clients.stats), 30, "10 frames per browser")
        assert len(playground.server.get_clients()) == 2
        assert "browsers** 2" in playground.status_text()
        assert not any(s.errors for s in clients.stats), clients.stats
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


def _serve(port: int, data_dir: Path, **popen: Any) -> subprocess.Popen:
    """`smolvla-playground serve --port PORT` in a child process, its stdout piped."""
    serve = ["serve", "--port", str(port), "--data-dir", str(data_dir)]
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli.main", *serve],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        **popen,
    )


def test_busy_port_moves_to_the_next_one_and_says_so(tmp_path) -> None:
    """`serve --port P` with P taken: the terminal says which port it serves on instead, and
    the page is there."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert _port_busy("127.0.0.1", port)
        child = _serve(port, tmp_path / "data")
        try:
            lines = lines_until(child, "SmolVLA Playground at ", timeout_s=120)
            moved = [line for line in lines if "is busy" in line]
            assert len(moved) == 1, lines
            served = int(lines[-1].split("http://localhost:")[1].split()[0])
            assert served != port
            assert moved[0] == f"port {port} is busy; serving on port {served} instead"
            assert "<html" in _get(f"http://127.0.0.1:{served}/").lower()
        finally:
            child.send_signal(signal.SIGINT)  # Ctrl-C
            try:
                rc = child.wait(timeout=60)
            finally:
                child.kill()
    assert rc == 0  # Ctrl-C stops it cleanly
    assert not _port_busy("127.0.0.1", port)  # positive control: a free port is not busy


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a background job of a script


def test_ctrl_c_and_sigterm_stop_serve_even_when_its_launcher_ignored_sigint(tmp_path) -> None:
    """Started from a non-interactive shell's background job, a process inherits SIGINT
    ignored (Python keeps it so); `serve` still stops on Ctrl-C, and on SIGTERM (`docker
    stop`) through the same clean stop, exit code 0 both times."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        child = _serve(0, tmp_path / "data", preexec_fn=_ignore_sigint)
        try:
            lines = lines_until(child, "SmolVLA Playground at ", timeout_s=120)
            served = int(lines[-1].split("http://localhost:")[1].split()[0])
            child.send_signal(sig)
            rc = child.wait(timeout=60)
        finally:
            child.kill()
        assert rc == 0, (sig, rc)
        assert not _port_busy("127.0.0.1", served)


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


def test_a_refusal_stays_visible_when_the_run_before_it_ends(playground: Playground) -> None:
    """An instruction refused while another runs is still shown after that run reports Done."""
    app = playground
    app.panel.text.value = "put the red cube in the bin"
    app.panel._submit(None)  # what Enter / Run does, as the local user
    app.panel.text.value = "dance for me"
    app.panel._submit(None)
    assert "**Not run:**" in app.panel.message.content
    _wait(lambda: app.runtime.status().state == "done", 60, "the scripted run to finish")
    app.panel.refresh()
    shown = app.panel.message.content
    assert "**Done:** put the red cube in the bin" in shown and "**Not run:**" in shown
    app.panel.text.value = "put the blue cube in the bin"
    app.panel._submit(None)  # a new run clears the old refusal
    assert "Not run" not in app.panel.message.content
