"""`smolvla-playground demos` writes a LeRobot v3 dataset that lerobot loads offline."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from app.cli.main import main
from policy.features import ACTION, FPS, STATE, image_key
from scenes.so100 import FEATURE_NAMES


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.slow
def test_demos_dataset_loads_in_lerobot_and_resume_appends(tmp_path: Path, capsys) -> None:
    out = tmp_path / "pick_red"
    rc = main(
        [
            "demos",
            "--task",
            "pick_place",
            "--episodes",
            "2",
            "--seed",
            "0",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    summary = _last_json(capsys)
    assert summary["episodes_kept"] == 2 and summary["dataset_episodes"] == 2

    ds = LeRobotDataset("local/pick_red", root=out, video_backend="pyav")
    assert ds.fps == FPS and ds.num_episodes == 2
    assert ds.meta.robot_type == "so100_follower"
    assert ds.features[STATE]["names"] == list(FEATURE_NAMES)
    assert ds.features[ACTION]["shape"] == (6,)
    for cam in ("top", "wrist"):
        assert ds.features[image_key(cam)]["dtype"] == "video"
    tasks = set(ds.meta.tasks.index)
    assert tasks and all("red" in t and ("bin" in t or "box" in t or "basket" in t) for t in tasks)
    for key in (STATE, ACTION):
        assert key in ds.meta.stats and len(ds.meta.stats[key]["mean"]) == 6
    item = ds[0]
    assert item[image_key("top")].shape == (3, 256, 256)
    assert item["task"] in tasks

    rc = main(
        [
            "demos",
            "--task",
            "pick_place",
            "--episodes",
            "1",
            "--seed",
            "5",
            "--out",
            str(out),
            "--resume",
        ]
    )
    assert rc == 0
    assert LeRobotDataset("local/pick_red", root=out, video_backend="pyav").num_episodes == 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--task", "pick_plac", "--episodes", "1"], "did you mean"),
        (["--task", "sort", "--episodes", "0"], "positive"),
        (["--task", "sort", "--episodes", "-3"], "positive"),
        (["--task", "sort", "--episodes", "1", "--speed", "0"], "--speed"),
        (["--task", "sort", "--episodes", "1", "--speed", "nan"], "--speed"),
    ],
)
def test_demos_bad_input(tmp_path: Path, capsys, argv: list[str], message: str) -> None:
    rc = main(["demos", *argv, "--out", str(tmp_path / "ds")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_demos_refuses_to_overwrite(tmp_path: Path, capsys) -> None:
    out = tmp_path / "existing"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc = main(["demos", "--task", "sort", "--episodes", "1", "--out", str(out)])
    assert rc == 2
    assert "--resume" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    rc = main(["demos", "--task", "sort", "--episodes", "1", "--out", str(out), "--resume"])
    assert rc == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err
