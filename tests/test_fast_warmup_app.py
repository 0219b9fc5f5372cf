"""The app while SmolVLA's fast path warms up: the control tick keeps its rate, the panel says
"warming up", and the fast path takes over without a restart."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from app.ui.playground import Playground, ServeConfig


def test_warm_up_does_not_block_the_tick_and_shows_in_the_panel(
    tmp_path: Path, held_fast_path: threading.Event
) -> None:
    release = held_fast_path
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", policy="tiny"))
    app.start()
    try:
        time.sleep(1.0)
        s0, t0 = app.sim.stats(), time.perf_counter()
        time.sleep(3.0)
        rate = (app.sim.stats().ticks - s0.ticks) / (time.perf_counter() - t0)  # [Hz]
        assert rate > 20.0, rate  # 30 Hz nominal, on 2 shared cores
        app.panel.refresh()
        assert "inference: stock (fast path warming up: fast)" in app.panel.counters.content
        release.set()
        switch = app.runtime.policy.fast
        assert switch.wait(timeout=300), app.runtime.policy.speed_status()
        choosers = switch.handle.thread_choosers  # no chunk served yet: warm-up forgotten
        assert choosers and all(sum(c.calls.values()) == 0 for c in choosers)
        app.panel.refresh()
        assert "inference: fast (fast: bf16" in app.panel.counters.content
    finally:
        release.set()
        app.stop()
