"""The added-latency setting takes effect on the next chunk without stopping the run (issue 18):
the real app's runtime, the scripted expert on the sim thread."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest

from app.ui.playground import Playground, ServeConfig
from policy.runtime.latency import LatencyPolicy


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_a_latency_change_applies_to_the_next_chunk_and_the_run_goes_on(tmp_path: Path) -> None:
    app = Playground(ServeConfig(port=0, data_dir=tmp_path))
    app.start()
    try:
        instruction = "sort the cubes by colour"  # long enough to outlast the change
        app.runtime.run(instruction)
        app.sim.set_driver(app.runtime.driver)
        _wait(lambda: app.runtime.status().chunks_received >= 2, 60, "two chunks")
        before = app.runtime.status()
        assert before.latency_mean_s < 0.3  # the scripted expert plans in milliseconds
        app.runtime.set_latency(0.4)
        _wait(lambda: app.runtime.status().chunks_received >= before.chunks_received + 3, 60,
              "three more chunks")  # fmt: skip
        after = app.runtime.status()
        assert after.state == "running" and after.instruction == instruction  # not restarted
        assert after.action_step > before.action_step  # the same run went on
        assert after.latency_p95_s >= 0.4  # later chunks took the new latency
        assert app.runtime.latency_s == 0.4
        with pytest.raises(ValueError, match="0 to 10 s"):
            app.runtime.set_latency(float("nan"))
        assert app.runtime.latency_s == 0.4  # a refused value changes nothing
    finally:
        app.stop()


def test_latency_policy_refuses_non_finite_and_negative_values() -> None:
    class Nothing:
        name, chunk_size, cameras, needs_cubes = "x", 1, (), False

    p = LatencyPolicy(Nothing())  # type: ignore[arg-type]
    for bad in (float("nan"), float("inf"), -1.0, 1e308):
        with pytest.raises(ValueError):
            p.latency_s = bad
    p.latency_s = 2.5
    assert p.latency_s == 2.5 and p.name == "x+2.5s"
