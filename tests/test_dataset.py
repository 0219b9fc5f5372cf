"""DatasetWriter: episodes written here load in lerobot, append, and survive SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from policy.data.journal import EpisodeJournal
from policy.data.store import list_datasets, recover_dataset, trash_dataset
from policy.data.writer import (
    DatasetNameError,
    DatasetWriter,
    EmptyEpisodeError,
)
from policy.features import ACTION, FPS, IMAGE_SIZE, ROBOT_TYPE, STATE, dataset_features
from scenes.env import TabletopEnv
from tests.support.child_output import lines_until

ROOT = Path(__file__).resolve().parents[1]
TICKS = 12  # control ticks per test episode


def record(env: TabletopEnv, ticks: int, seed: int) -> tuple[np.ndarray, ...]:
    """Step the env `ticks` times with a moving target; (qpos, states, actions) per tick."""
    env.reset(seed)
    qpos, states, actions = [], [], []
    for t in range(ticks):
        target = env.target()
        target[0] += 2.0 * t  # [deg] sweep the shoulder
        states.append(env.joints())
        actions.append(target)
        env.step(target)
        qpos.append(env.snapshot().qpos)
    return np.array(qpos), np.array(states), np.array(actions)


def load(data_dir: Path, name: str) -> LeRobotDataset:
    return LeRobotDataset(f"local/{name}", root=data_dir / name, video_backend="pyav")


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """A dataset `demo` of two rendered-after episodes of a real TabletopEnv."""
    data_dir = tmp_path_factory.mktemp("data")
    env = TabletopEnv()
    writer = DatasetWriter(data_dir, "demo")
    timings = []
    for ep, task in enumerate(("pick up the red cube", "push the blue cube")):
        qpos, states, actions = record(env, TICKS + ep, seed=ep)
        timings.append(writer.write_episode_from_qpos(qpos, states, actions, task, model=env.model))
    return data_dir, timings


def test_episodes_load_in_lerobot(two_episodes: tuple[Path, list]) -> None:
    data_dir, timings = two_episodes
    ds = load(data_dir, "demo")
    assert ds.fps == FPS
    assert ds.meta.robot_type == ROBOT_TYPE
    for key, ft in dataset_features().items():
        assert tuple(ds.features[key]["shape"]) == ft["shape"]
    assert ds.num_episodes == 2
    assert len(ds) == 2 * TICKS + 1
    assert [int(e["length"]) for e in ds.meta.episodes] == [TICKS, TICKS + 1]
    assert set(ds.meta.tasks.index) == {"pick up the red cube", "push the blue cube"}
    for key in (STATE, ACTION, "observation.images.top", "observation.images.wrist"):
        assert {"mean", "std", "min", "max"} <= set(ds.meta.stats[key])
    item = ds[TICKS + 3]  # episode 1, frame 3
    assert item["episode_index"].item() == 1
    assert item["task"] == "push the blue cube"
    for cam in ("top", "wrist"):
        img = item[f"observation.images.{cam}"]
        assert tuple(img.shape) == (3, IMAGE_SIZE, IMAGE_SIZE)
        assert 0.0 <= img.min() and img.max() <= 1.0 and img.std() > 0.01  # a real picture
    assert [t.episode_index for t in timings] == [0, 1]
    assert all(t.render_s > 0 and t.encode_s > 0 for t in timings)


def test_state_and_action_round_trip(tmp_path: Path) -> None:
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    states = np.arange(30, dtype=np.float32).reshape(5, 6)
    frames = [(s, s + 0.5, {"top": img, "wrist": img}) for s in states]
    DatasetWriter(tmp_path, "rt").write_episode(frames, "hold still")
    ds = load(tmp_path, "rt")
    np.testing.assert_allclose(ds[4][STATE].numpy(), states[4])
    np.testing.assert_allclose(ds[4][ACTION].numpy(), states[4] + 0.5)
    assert ds[4]["timestamp"].item() == pytest.approx(4 / FPS)


def test_append_to_existing_dataset(two_episodes: tuple[Path, list]) -> None:
    data_dir, _ = two_episodes
    env = TabletopEnv()
    qpos, states, actions = record(env, 5, seed=3)
    writer = DatasetWriter(data_dir, "demo")  # a fresh writer resumes from disk
    assert writer.num_episodes == 2
    timing = writer.write_episode_from_qpos(qpos, states, actions, "stack", model=env.model)
    assert timing.episode_index == 2
    ds = load(data_dir, "demo")
    assert ds.num_episodes == 3 and len(ds) == 2 * TICKS + 1 + 5
    assert ds[len(ds) - 1]["task"] == "stack"
    summary = {s.name: s for s in list_datasets(data_dir)}["demo"]
    assert (summary.episodes, summary.frames, summary.fps) == (3, 2 * TICKS + 6, FPS)
    assert set(summary.tasks) == {"pick up the red cube", "push the blue cube", "stack"}


@pytest.mark.parametrize("name", ["", "../evil", "a/b", "x" * 65, "with space", ".hidden"])
def test_bad_names_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(DatasetNameError, match="invalid dataset name"):
        DatasetWriter(tmp_path, name)
    assert list(tmp_path.iterdir()) == []


def test_empty_episode_refused(tmp_path: Path) -> None:
    writer = DatasetWriter(tmp_path, "empty")
    with pytest.raises(EmptyEpisodeError, match="0 frames"):
        writer.write_episode([], "nothing")
    with pytest.raises(EmptyEpisodeError, match="0 frames"):
        writer.write_episode_from_qpos(np.zeros((0, 10)), [], [], "nothing", model=None)
    assert not (tmp_path / "empty").exists()
    assert list_datasets(tmp_path) == []


def test_bad_frame_refused_before_writing(tmp_path: Path) -> None:
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    small = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="camera 'wrist'"):
        DatasetWriter(tmp_path, "bad").write_episode(
            [(np.zeros(6), np.zeros(6), {"top": img, "wrist": small})], "t"
        )
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid_frames", "after_meta"])
def test_sigkill_keeps_saved_episodes(tmp_path: Path, mode: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    with tempfile.TemporaryFile("w+") as err:  # a file: lerobot's logs cannot fill a pipe
        child = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "_dataset_child.py"), str(tmp_path), mode],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            env=env,
            cwd=ROOT,
        )
        try:
            marker = "rendered 45 of 90" if mode == "mid_frames" else "rendering 2"
            lines = lines_until(child, marker, timeout_s=300)
            if mode == "mid_frames":  # the child waits half-way through episode 2 for this
                child.send_signal(signal.SIGKILL)
            rc = child.wait(timeout=120)
        finally:
            child.kill()
        assert child.stdout is not None
        lines += child.stdout.read().splitlines()
        err.seek(0)
        assert rc == -signal.SIGKILL, err.read()
    assert lines[:2] == ["saved 0", "saved 1"] and "saved 2" not in lines, lines
    info = json.loads((tmp_path / "crash" / "meta" / "info.json").read_text())
    if mode == "after_meta":  # lerobot had already counted the unfinished episode
        assert info["total_episodes"] == 3
    assert EpisodeJournal(tmp_path / "crash").is_open  # killed inside the append
    assert recover_dataset(tmp_path, "crash")  # the killed append was journaled: undone
    ds = load(tmp_path, "crash")
    assert ds.num_episodes == 2 and len(ds) == 16
    assert ds[15]["task"] == "task 1"
    assert tuple(ds[15]["observation.images.top"].shape) == (3, IMAGE_SIZE, IMAGE_SIZE)
    # and recording goes on after the crash
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    DatasetWriter(tmp_path, "crash").write_episode(
        [(np.zeros(6), np.zeros(6), {"top": img, "wrist": img})] * 4, "after the crash"
    )
    ds = load(tmp_path, "crash")
    assert ds.num_episodes == 3 and len(ds) == 20 and ds[19]["task"] == "after the crash"
    assert not any(p.name.startswith(".journal") for p in tmp_path.iterdir())


def test_concurrent_saves_wait_for_each_other(tmp_path: Path) -> None:
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    frames = [(np.zeros(6), np.zeros(6), {"top": img, "wrist": img})] * 4
    errors: list[BaseException] = []

    def save(i: int) -> None:
        try:
            DatasetWriter(tmp_path, "busy").write_episode(frames, f"task {i}")
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=save, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    ds = load(tmp_path, "busy")
    assert ds.num_episodes == 3 and len(ds) == 12
    assert set(ds.meta.tasks.index) == {"task 0", "task 1", "task 2"}


def test_trash_moves_a_dataset_aside_and_keeps_it(tmp_path: Path) -> None:
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    states = np.zeros((3, 6), dtype=np.float32)
    DatasetWriter(tmp_path, "old").write_episode(
        [(s, s, {"top": img, "wrist": img}) for s in states], "hold still"
    )
    dest = trash_dataset(tmp_path, "old")
    assert [d.name for d in list_datasets(tmp_path)] == []  # gone from the list
    assert dest.parent == tmp_path / ".trash" and (dest / "meta" / "info.json").is_file()
    with pytest.raises(DatasetNameError, match="no dataset named"):
        trash_dataset(tmp_path, "old")
    with pytest.raises(DatasetNameError):
        trash_dataset(tmp_path, "../etc")  # a browser's text never becomes a path
