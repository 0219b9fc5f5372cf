"""Recovery starts: the arm begins where a failing policy ends up, and the expert still succeeds
from there, so demos recorded from them show the correction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from app.cli.main import main
from app.runtime.rollout import run_episode
from policy.expert.grasp import GRIP_SHUT, in_bin
from policy.expert.recovery import KINDS, place_arm_for_recovery
from policy.expert.scripted import ScriptedExpert
from policy.features import STATE
from scenes.env import TabletopEnv
from scenes.so100 import sim_to_so100
from scenes.tabletop import HOME_QPOS
from scenes.tasks import make_task


@pytest.fixture(scope="module")
def expert(env: TabletopEnv) -> ScriptedExpert:
    return ScriptedExpert(env.model)


def test_a_bin_start_is_above_the_bin_with_the_jaws_shut(env: TabletopEnv) -> None:
    env.reset(3)
    kind = place_arm_for_recovery(env, "red", np.random.default_rng(0), kind="bin")
    assert kind == "bin"
    tcp = env.tcp_pos()
    assert in_bin(tcp[:2]) and tcp[2] > 0.06
    assert env.joints()[5] < GRIP_SHUT  # shut on nothing
    np.testing.assert_allclose(env.target(), env.joints(), atol=1e-6)  # held where it is
    for _ in range(10):  # and it stays there: the targets hold it at rest
        env.step(None)
    assert np.linalg.norm(env.tcp_pos() - tcp) < 0.005


def test_a_missed_start_is_beside_the_instructed_cube(env: TabletopEnv) -> None:
    env.reset(4)
    place_arm_for_recovery(env, "blue", np.random.default_rng(1), kind="missed")
    d = np.linalg.norm(env.tcp_pos()[:2] - env.cube_pos("blue")[:2])
    assert 0.015 < d < 0.05


@pytest.mark.parametrize("kind", list(KINDS))
def test_the_expert_succeeds_from_every_kind_of_start(
    env: TabletopEnv, expert: ScriptedExpert, kind: str
) -> None:
    task = make_task("pick_place", "green")
    starts: list[np.ndarray] = []

    def start(e: TabletopEnv) -> None:
        place_arm_for_recovery(e, "green", np.random.default_rng(5), expert.ik, kind=kind)
        starts.append(e.joints_rad())

    result = run_episode(env, task, expert, seed=11, on_reset=start)
    assert result.success and result.lifted == "green"
    assert np.linalg.norm(starts[0][:5] - HOME_QPOS[:5]) > 0.2  # it did not start at home


def test_unknown_kinds_and_bad_joints_are_refused(env: TabletopEnv) -> None:
    with pytest.raises(ValueError, match="unknown recovery start"):
        place_arm_for_recovery(env, "red", np.random.default_rng(0), kind="table")
    with pytest.raises(ValueError, match="6 finite"):
        env.set_arm(np.r_[HOME_QPOS[:5], np.nan])


@pytest.mark.slow
def test_demos_from_recovery_starts_record_the_start_pose(tmp_path: Path, capsys) -> None:
    out = tmp_path / "rec_red"
    rc = main(["demos", "--task", "pick_place(red)", "--episodes", "1", "--seed", "40",
               "--start", "recovery", "--out", str(out), "--json"])  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["start"] == "recovery" and sum(summary["recovery_starts"].values()) == 1
    ds = LeRobotDataset("local/rec_red", root=out, video_backend="pyav")
    first = ds[0][STATE].numpy()
    home = sim_to_so100(HOME_QPOS)
    assert np.abs(first[:5] - home[:5]).max() > 5.0  # SO-100 units: far from home


@pytest.mark.slow
def test_demos_handed_over_from_a_policy_start_where_it_left_the_arm(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--start policy`: a learned policy (here the tiny random one) drives first, the demo is
    the expert's correction from there, and only the expert's part is recorded."""
    out = tmp_path / "dg_red"
    rc = main(["demos", "--task", "pick_place(red)", "--episodes", "1", "--seed", "40",
               "--start", "policy", "--policy", "tiny", "--handover", "0.5", "0.6",
               "--out", str(out), "--json"])  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert (summary["start"], summary["policy"], summary["handover_s"]) == (
        "policy",
        "tiny",
        [0.5, 0.6],
    )
    assert summary["recovery_starts"] == {"policy": 1} and summary["episodes_kept"] == 1
    ds = LeRobotDataset("local/dg_red", root=out, video_backend="pyav")
    first = ds[0][STATE].numpy()
    home = sim_to_so100(HOME_QPOS)
    assert np.abs(first[:5] - home[:5]).max() > 1.0  # SO-100 units: the policy moved it


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--handover", "0", "1"], "--handover: want 0 < MIN <= MAX <= 10 s"),
        (["--handover", "2", "1"], "--handover: want 0 < MIN <= MAX"),
        (["--handover", "nan", "1"], "got nan 1"),
        (["--handover", "1", "11"], "half the task's time limit"),
        (["--policy", "scripted"], "wants a learned policy, not 'scripted'"),
        (["--policy", "/no/such/ckpt"], "cannot use policy '/no/such/ckpt'"),
    ],
)
def test_a_bad_policy_start_is_refused_with_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    out = tmp_path / "dg"
    rc = main(["demos", "--task", "pick_place(red)", "--episodes", "1", "--start", "policy",
               "--out", str(out), *argv])  # fmt: skip
    err = capsys.readouterr().err
    assert rc != 0 and says in err, err
    assert not out.exists()  # nothing written
