"""The app while SmolVLA's fast path warms up: the control tick runs on, the panel says
"warming up", and the fast path takes over without a restart."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from app.ui.playground import Playground, ServeConfig
from policy.smolvla.fast import accelerate as sf
from tests.browser import wait_until
from tests.support.cpu import needs_packed_linear


@needs_packed_linear
def test_warm_up_does_not_block_the_tick_and_shows_in_the_panel(
    tmp_path: Path, held_fast_path: threading.Event, monkeypatch: pytest.MonkeyPatch
) -> None:
    release, entered = held_fast_path, threading.Event()
    held = sf.accelerate  # the fixture's: waits for `release`

    def entering(policy, preset):  # says when the warm-up thread has started building
        entered.set()
        return held(policy, preset)

    monkeypatch.setattr(sf, "accelerate", entering)
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", policy="tiny"))
    app.start()
    try:
        switch = app.runtime.policy.fast
        assert entered.wait(timeout=120), "the fast path's warm-up never started"
        ticks = app.sim.stats().ticks
        wait_until(lambda: app.sim.stats().ticks > ticks + 30, 60, "30 ticks during the warm-up")
        assert switch.state == "warming" and not release.is_set()  # still warming meanwhile
        app.panel.refresh()
        assert "inference: stock (fast path warming up: fast)" in app.panel.counters.content
        release.set()
        assert switch.wait(timeout=300), app.runtime.policy.speed_status()
        choosers = switch.handle.thread_choosers  # no chunk served yet: warm-up forgotten
        assert choosers and all(sum(c.calls.values()) == 0 for c in choosers)
        app.panel.refresh()
        assert "inference: fast (fast: bf16" in app.panel.counters.content
    finally:
        release.set()
        app.stop()
