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
