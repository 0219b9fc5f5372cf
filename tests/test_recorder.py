"""Recording through the record panel's own methods (what its buttons call) into LeRobot v3
datasets that load in lerobot; bad input is refused; SIGKILL mid-episode loses nothing saved."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from app.runtime.recorder import RecorderError
from app.runtime.sim_thread import SetPaused
from app.ui.playground import Playground
from policy.data.journal import EpisodeJournal
from policy.data.store import list_datasets
from policy.data.writer import EmptyEpisodeError
from policy.features import ACTION, FPS, IMAGE_SIZE, STATE, dataset_features
from tests.browser import wait_until
from tests.support.child_output import lines_until

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 10  # control ticks per test episode (rendering is slow on 2 shared cores)


def _record(app: Playground, task: str, frames: int, lift: float) -> None:
    """Start, jog the gripper by `lift` [m], stop after `frames` ticks: like the buttons."""
    panel, rec = app.record_panel, app.recorder
    rec.max_frames = frames
    panel.task.value = task
    panel.start()
    app.teleop.jog(np.array([0.0, 0.0, lift]))
    end = time.time() + 60
    while rec.frames < frames and time.time() < end:
        time.sleep(0.05)
    panel.stop()


def _save(app: Playground, dataset: str) -> None:
    app.record_panel.dataset.value = dataset
    app.record_panel.save()
    assert app.recorder.job is not None
    app.recorder.job.wait(300)


def _load(data_dir: Path, name: str) -> LeRobotDataset:
    return LeRobotDataset(f"local/{name}", root=data_dir / name, video_backend="pyav")


def test_two_episodes_through_the_ui_path_load_in_lerobot(playground: Playground) -> None:
    app = playground
    data_dir = app.config.data_dir
    app.teleop_panel.take_over()
    _record(app, "lift the gripper", FRAMES, 0.03)
    first = app.recorder.episode
    assert first is not None and first.frames == FRAMES
    _save(app, "demos")
    _record(app, "lower the gripper", FRAMES + 2, -0.03)
    _save(app, "demos")  # appends

    ds = _load(data_dir, "demos")
    assert ds.fps == FPS and ds.num_episodes == 2 and len(ds) == 2 * FRAMES + 2
    for key, ft in dataset_features().items():
        assert tuple(ds.features[key]["shape"]) == ft["shape"]
    assert [int(e["length"]) for e in ds.meta.episodes] == [FRAMES, FRAMES + 2]
    assert set(ds.meta.tasks.index) == {"lift the gripper", "lower the gripper"}
    for key in (STATE, ACTION, "observation.images.top", "observation.images.wrist"):
        assert {"mean", "std", "min", "max"} <= set(ds.meta.stats[key])
    item = ds[3]
    np.testing.assert_allclose(item[STATE].numpy(), first.states[3], atol=1e-4)
    np.testing.assert_allclose(item[ACTION].numpy(), first.actions[3], atol=1e-4)
    assert item["task"] == "lift the gripper"
    assert tuple(item["observation.images.wrist"].shape) == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert float(item["observation.images.top"].std()) > 0.01  # a real picture, not blank
    # action at t is what moved the state to t + 1 (the jog lifts the arm)
    assert not np.allclose(first.actions[0], first.actions[-1])
    (summary,) = list_datasets(data_dir)
    assert (summary.episodes, summary.frames) == (2, 2 * FRAMES + 2)
    end = time.time() + 30  # the panel's refresh loop shows the saved episode
    while "| demos | 2 |" not in app.record_panel.table.content and time.time() < end:
        time.sleep(0.1)
    assert "| demos | 2 |" in app.record_panel.table.content

    app.record_panel.export()  # the HTML replay of the last saved episode
    end = time.time() + 120
    while app.record_panel.exported is None and time.time() < end:
        time.sleep(0.2)
    page = (data_dir / "replays" / "demos-1.html").read_text()
    assert "__VISER_EMBED_DATA__" in page and "lower the gripper" in page


def test_bad_input_is_refused_and_nothing_saved_is_lost(playground: Playground) -> None:
    app, panel, rec = playground, playground.record_panel, playground.recorder
    panel.task.value = "   "
    panel._guard(panel.start)  # what the button does: a message, no exception
    assert "Type the task" in panel.message.content and rec.state == "idle"
    with pytest.raises(RecorderError):
        rec.save("demos")  # nothing recorded yet
    app.sim.submit(SetPaused(True))  # no ticks: an episode of 0 frames
    wait_until(lambda: app.sim.stats().paused, 30, "the sim to pause")
    rec.start("empty")
    time.sleep(0.3)
    rec.stop()
    with pytest.raises(EmptyEpisodeError):
        rec.save("demos")
    app.sim.submit(SetPaused(False))
    _record(app, "a short one", 4, 0.01)
    for bad in ("", "../up", "with space", "x" * 65):
        panel.dataset.value = bad
        panel._guard(panel.save)
        assert "invalid dataset name" in panel.message.content
    assert rec.state == "stopped" and rec.episode is not None  # still there to save
    _save(app, "ok_name")
    assert [d.episodes for d in list_datasets(app.config.data_dir)] == [1]
    panel._guard(panel.discard)
    assert rec.episode is None


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["recording", "saving"])
def test_sigkill_mid_episode_keeps_saved_episodes(tmp_path: Path, mode: str) -> None:
    """The server is killed while episode 1 is recorded, or half-way through rendering it into
    the dataset (the child stops there until it is killed): episode 0 is all there is."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    child = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "_recorder_child.py"), str(tmp_path), mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        marker = "recording 1" if mode == "recording" else "rendered 45 of 90"
        lines = lines_until(child, marker, timeout_s=300)
        child.send_signal(signal.SIGKILL)  # the child records on, or waits mid-episode
        assert child.wait(timeout=60) == -signal.SIGKILL
    finally:
        child.kill()
    assert child.stdout is not None
    lines += child.stdout.read().splitlines()
    assert "saved 0" in lines and "saved 1" not in lines, lines
    journal = EpisodeJournal(tmp_path / "crash")
    assert journal.is_open == (mode == "saving")  # killed inside the append (or before it)
    (summary,) = list_datasets(tmp_path)  # recovers a half-done append first
    assert not journal.is_open
    assert (summary.name, summary.episodes, summary.frames) == ("crash", 1, 10)
    ds = _load(tmp_path, "crash")
    assert ds.num_episodes == 1 and len(ds) == 10 and ds[9]["task"] == "task 0"
    assert tuple(ds[9]["observation.images.top"].shape) == (3, IMAGE_SIZE, IMAGE_SIZE)
