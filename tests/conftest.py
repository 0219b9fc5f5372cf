"""Shared fixtures: a default tabletop per test module, a bare viser server, the Finetune panel
on it, and a running playground on a free loopback port."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    import viser

    from app.ui.panels.finetune import FinetunePanel

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from policy.data.realtime import no_realtime  # noqa: E402
from scenes.env import TabletopEnv  # noqa: E402

# Before any test starts a thread: a test that encodes video (SVT-AV1) must not turn pytest's
# threads SCHED_FIFO, which would starve the servers and Chromium it starts (realtime.py).
no_realtime()

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"


@pytest.fixture(scope="module")
def env() -> TabletopEnv:
    """A default tabletop (no randomisation), shared by one module's tests, which reset it."""
    return TabletopEnv()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    """A bare viser server on a free loopback port, stopped afterwards."""
    import viser

    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def finetune_panel(
    server: viser.ViserServer, tmp_path: Path
) -> Iterator[tuple[FinetunePanel, list[tuple[str, str]]]]:
    """The Finetune panel (and its Policy folder) on `server`, on an empty data dir under
    `tmp_path`, running the scripted expert; and the (level, text) notifications it sent."""
    from app.runtime.policy_runtime import PolicyRuntime
    from app.ui.panels.finetune import FinetunePanel
    from policy.expert.scripted import ScriptedExpert
    from policy.runtime.controller import AsyncConfig

    data = tmp_path / "data"
    data.mkdir()
    env = TabletopEnv()
    runtime = PolicyRuntime(env.model, ScriptedExpert(env.model), AsyncConfig())
    messages: list[tuple[str, str]] = []
    panel = FinetunePanel(server, runtime, data, lambda lvl, text: messages.append((lvl, text)))
    try:
        yield panel, messages
    finally:
        runtime.close()


@pytest.fixture
def artifacts() -> Path:
    """Where tests save screenshots and logs for people to look at (gitignored)."""
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture
def playground(tmp_path: Path) -> Iterator:
    from app.ui.playground import Playground, ServeConfig

    app = Playground(ServeConfig(host="127.0.0.1", port=0, data_dir=tmp_path / "data"))
    app.start()
    try:
        yield app
    finally:
        app.stop()


@pytest.fixture
def classroom(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator:
    """A running playground with roles on: the teacher passcode is the test module's
    `PASSCODE`."""
    from app.ui.playground import Playground, ServeConfig

    passcode = request.module.PASSCODE
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", teacher_passcode=passcode))
    app.start()
    try:
        yield app
    finally:
        app.stop()


@pytest.fixture
def chromium() -> None:
    from tests.browser import CHROMIUM, chromium_available

    if not chromium_available():
        pytest.fail(f"browser tests need Debian Chromium at {CHROMIUM}: apt-get install chromium")


@pytest.fixture
def held_fast_path(monkeypatch: pytest.MonkeyPatch) -> Iterator:
    """SmolVLA's fast-path warm-up waits until the test sets the returned event (so a test can
    look at the app while stock serves); released at teardown in any case."""
    import threading

    from policy.smolvla.fast import accelerate as sf

    release = threading.Event()
    accelerate = sf.accelerate

    def held_accelerate(policy, preset):  # the warm-up thread waits here until released
        assert release.wait(300)
        return accelerate(policy, preset)

    monkeypatch.setattr(sf, "accelerate", held_accelerate)
    yield release
    release.set()
