"""What the Record panel says while a save runs: the phase, frames rendered and time left."""

from __future__ import annotations

import time

import pytest

from app.runtime.recorder import RENDER_SHARE, SaveJob


def test_a_save_reports_its_phase_and_an_estimate() -> None:
    job = SaveJob(dataset="demos", frames=90)
    assert job.eta_s() is None and job.describe() == "rendering 0 / 90 frames"
    job.started_s = time.monotonic() - 4.0  # 4 s in, half the frames rendered
    job.progress = RENDER_SHARE * 0.5
    assert job.describe().startswith("rendering 45 / 90 frames, about ")
    assert job.eta_s() == pytest.approx(4.0 * (1 - 0.4) / 0.4, rel=0.05)
    job.stage, job.progress = "encoding", 0.9
    assert job.describe().startswith("encoding the video, about ")
    job.stage = "saved"
    job.done.set()
    assert job.eta_s() == 0.0 and job.describe() == "saved"
