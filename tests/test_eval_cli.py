"""`smolvla-playground eval`, run in-process: the JSON line, determinism, bad input, video."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli.main import main


def _eval(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    rc = main(["eval", *args, "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out.strip().splitlines()[-1])


def test_json_line_reports_the_episodes(capsys: pytest.CaptureFixture[str]) -> None:
    s = _eval(capsys, "--task", "pick_place", "--episodes", "2", "--seed", "3")
    assert s["task"] == "pick_place(red)" and s["episodes"] == 2 and s["policy"] == "scripted"
    assert s["successes"] == 2 and s["success_rate"] == 1.0
    assert [e["seed"] for e in s["per_episode"]] == [3, 4]
    assert all(e["success"] and 0 < e["time_s"] < 20 for e in s["per_episode"])
    mean = sum(e["time_s"] for e in s["per_episode"]) / 2
    assert s["mean_time_to_success_s"] == pytest.approx(mean)
    assert s["idle_ticks"] == 0 and s["mean_latency_s"] == 0.0


def test_same_seed_same_json(capsys: pytest.CaptureFixture[str]) -> None:
    args = ("--task", "stack(red,blue)", "--episodes", "2", "--seed", "1", "--latency", "0.3")
    first, second = _eval(capsys, *args), _eval(capsys, *args)
    assert first == second
    assert first["mean_latency_s"] == pytest.approx(0.3) and first["threshold"] == 0.7


def test_instruction_replaces_the_phrasing(capsys: pytest.CaptureFixture[str]) -> None:
    text = "Put the GREEN block on top of the red one!"
    s = _eval(capsys, "--task", "stack(green,red)", "--episodes", "1", "--instruction", text)
    assert s["instruction"] == text and s["success_rate"] == 1.0


def test_sync_latency_counts_idle_ticks(capsys: pytest.CaptureFixture[str]) -> None:
    s = _eval(capsys, "--task", "pick_place(blue)", "--episodes", "1", "--latency", "0.5",
              "--threshold", "0", "--aggregate", "latest_only")  # fmt: skip
    assert s["success_rate"] == 1.0 and s["idle_ticks"] >= 15  # one 0.5 s wait per chunk


BAD = [
    (["--task", "stak"], "did you mean 'stack'"),
    (["--task", "stack(red,red)"], "cannot stack the red cube on itself"),
    (["--task", "sort", "--episodes", "0"], "--episodes must be a positive number"),
    (["--task", "sort", "--aggregate", "median"], "valid names: weighted_average"),
    (["--task", "sort", "--threshold", "1.5"], "--threshold G must be in [0, 1]"),
    (["--task", "sort", "--latency", "-0.1"], "--latency must be >= 0"),
    (["--task", "sort", "--threads", "-1"], "--threads must be >= 0"),
    (["--task", "sort", "--policy", "/nonexistent/checkpoint"], "does not exist"),
    (["--task", "sort", "--instruction", "dance a jig"], "I can: put one cube"),
    (["--task", "sort", "--instruction", "put the red cube in the bin"], "but --task is sort"),
    (["--task", "sort", "--policy", "tiny", "--inference", "turbo"], "is not one of: stock, fast"),
]


@pytest.mark.parametrize(("args", "message"), BAD)
def test_bad_input_is_one_clear_line(
    capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    assert main(["eval", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err


@pytest.mark.slow  # software rendering: a few tenths of a second per frame
def test_video_is_a_playable_mp4(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import av

    out = tmp_path / "videos"
    s = _eval(capsys, "--task", "pick_place", "--episodes", "1", "--seed", "2",
              "--video", str(out), "--video-fps", "5")  # fmt: skip
    path = Path(s["per_episode"][0]["video"])
    assert path.parent == out and path.suffix == ".mp4" and path.stat().st_size > 0
    with av.open(str(path)) as container:
        frames = list(container.decode(video=0))
    ticks = s["per_episode"][0]["ticks"]
    assert len(frames) == -(-ticks // 6)  # every 6th tick at 5 fps
    image = frames[0].to_ndarray(format="rgb24")
    assert image.shape == (256, 256, 3) and image.std() > 1.0
    assert main(["eval", "--task", "pick_place", "--episodes", "1", "--seed", "2",
                 "--video", str(out)]) == 2  # fmt: skip
    assert "nothing is overwritten" in capsys.readouterr().err


def test_grounding_counts_which_cube_was_lifted(capsys: pytest.CaptureFixture[str]) -> None:
    s = _eval(capsys, "--task", "pick_place(green)", "--episodes", "2", "--seed", "0")
    assert s["grounding"] == {"instructed": "green", "lifted": 2, "right": 2, "wrong": 0}
    assert [e["lifted"] for e in s["per_episode"]] == ["green", "green"]
    # positive control: told to move another cube, the expert lifts that one: a wrong pick
    from app.runtime.rollout import run_episode
    from policy.expert.scripted import ScriptedExpert
    from scenes.env import TabletopEnv
    from scenes.tasks import PickPlace

    env = TabletopEnv()
    r = run_episode(env, PickPlace("green"), ScriptedExpert(env.model), seed=0,
                    instruction="put the blue cube in the bin")  # fmt: skip
    assert r.lifted == "blue" and not r.success
    assert _eval(capsys, "--task", "sort", "--episodes", "1")["grounding"] is None


def test_eval_reports_the_cubes_placed_when_an_episode_ends(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """On `sort` a failure can still have placed some cubes: `eval` says how many."""
    rc = main(["eval", "--task", "sort", "--episodes", "1", "--seed", "0"])
    table = capsys.readouterr().out
    assert rc == 0 and "cubes placed at the end: 3.00 of 3 on average" in table
    s = _eval(capsys, "--task", "sort", "--episodes", "1", "--seed", "0")
    assert s["cubes"] == 3 and s["mean_placed"] == 3.0 and s["successes"] == 1
    assert sorted(s["per_episode"][0]["placed"]) == ["blue", "green", "red"]
    # cut short, the expert has sorted some of the cubes only: a count between 0 and 3
    from dataclasses import dataclass
    from typing import ClassVar

    from app.runtime.rollout import run_episode
    from policy.expert.scripted import ScriptedExpert
    from scenes.env import TabletopEnv
    from scenes.tasks import Sort

    @dataclass(frozen=True)
    class ShortSort(Sort):
        time_limit_s: ClassVar[float] = 5.0  # [s] the expert sorts in about 9 s

    env = TabletopEnv()
    r = run_episode(env, ShortSort(), ScriptedExpert(env.model), seed=0)
    assert not r.success and 0 < len(r.placed) < 3 and r.placed[0] == "red"
