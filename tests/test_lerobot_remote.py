"""Interop with lerobot's own async policy server: a real `PolicyServer` on a free loopback port
serves a tiny SmolVLA built offline, and its actions are executed in the sim."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.runtime.observe import SnapshotCameras, observation
from policy.bridge.remote import LeRobotRemotePolicy, UntrustedPeerError, parse_address
from policy.runtime.controller import AsyncConfig, AsyncController
from policy.runtime.workers import InlineWorker
from policy.smolvla.offline import build_random_pretrained
from scenes.env import TabletopEnv


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def policy_server(tmp_path: Path):
    port = _free_port()
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lerobot.async_inference.policy_server",
            "--host=127.0.0.1",
            f"--port={port}",
            "--fps=30",
        ],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None, "lerobot's policy server exited"
            time.sleep(0.3)
        yield f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=20)


@pytest.mark.slow
def test_lerobot_policy_server_drives_the_sim(policy_server: str, tmp_path: Path) -> None:
    pretrained = build_random_pretrained(tmp_path / "tiny_smolvla", "tiny")
    remote = LeRobotRemotePolicy(policy_server, str(pretrained), chunk_size=50)
    env = TabletopEnv()
    worker = InlineWorker(remote, prepare=SnapshotCameras(env.model, remote.cameras))
    controller = AsyncController(worker, remote.chunk_size, AsyncConfig(threshold=0.5))
    controller.start("put the red cube in the bin")
    executed = []
    for _ in range(90):
        snap = env.snapshot()
        target = controller.step(env.tick, lambda task, s=snap: observation(s, task), snap)
        if target is not None:
            executed.append(target)
        env.step(target)
    status = controller.status()
    assert status.errors == 0, status.error
    assert status.chunks_received >= 2 and len(executed) == 90
    np.testing.assert_allclose(env.target(), executed[-1], atol=1e-6)  # the sim got them
    remote.close()


def test_untrusted_remote_address_is_refused() -> None:
    with pytest.raises(UntrustedPeerError, match="pickles"):
        LeRobotRemotePolicy("192.0.2.10:8080", "lerobot/smolvla_base")
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_address("localhost")
