"""`diagnose`: a policy on recorded frames, open loop. A policy that reproduces the recorded
actions scores ~0, the same policy with its action units wrong (radians for degrees) scores
large; the CLI writes its plot for a real (tiny) SmolVLA and refuses a dataset it cannot read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from policy.train.diagnose import DiagnoseError, open_loop, plot
from policy.types import ActionChunk, Observation
from tests.test_train_offline import write_dataset


class StatePlusOne:
    """The synthetic datasets' demonstrator: action = state + 1 (SO-100 units)."""

    name, chunk_size, cameras, needs_cubes = "state+1", 4, ("top",), False

    def __init__(self, radians: bool = False) -> None:
        self.radians = radians
        self.seen: list[tuple[tuple[int, ...], np.dtype]] = []

    def infer(self, obs: Observation) -> ActionChunk:
        img = obs.images["top"]
        self.seen.append((img.shape, img.dtype))
        a = np.asarray(obs.state, np.float64) + 1.0
        if self.radians:  # the classic unit mix-up: body joints in radians, not degrees
            a[:5] = np.deg2rad(a[:5])
        return ActionChunk(obs.timestep, np.tile(a, (self.chunk_size, 1)), obs.task)

    def reset(self) -> None:
        pass


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data"), "two_eps", episodes=2, ticks=12)


def test_a_matching_policy_scores_near_zero_and_wrong_units_score_large(
    dataset: Path, tmp_path: Path
) -> None:
    good = StatePlusOne()
    ok = open_loop(good, dataset, stride=3)
    assert len(ok.frame) == 8 and set(ok.episode.tolist()) == {0, 1}  # frames 0, 3, 6, 9 each
    assert ok.error < 1e-3
    assert all(shape[2] == 3 and dtype == np.uint8 for shape, dtype in good.seen)
    bad = open_loop(StatePlusOne(radians=True), dataset, stride=3)
    assert bad.error > 1.0 and np.all(bad.joint_error[:2] > 1.0)  # shoulder pan/lift spread most
    assert bad.joint_error[5] < 1e-3  # the gripper is in its own units in both
    png = plot(bad, tmp_path / "bad.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_policy_that_only_continues_the_state_is_found_out_further_ahead(
    dataset: Path,
) -> None:
    """The datasets' joints move 1 unit a frame: holding the current state+1 for the whole
    chunk matches the first step but not the action recorded 3 frames later."""
    ahead = open_loop(StatePlusOne(), dataset, stride=1, horizon=3)
    assert ahead.horizon == 3 and len(ahead.frame) == 2 * (12 - 3)  # frames with 3 after them
    assert np.allclose(ahead.recorded[:, 0] - ahead.predicted[:, 0], 3.0)  # 3 frames x 1 unit
    assert np.all(ahead.joint_error[:3] > 0.5)  # the joints that move, 3 units off of ~3.5
    assert np.all(ahead.joint_error[3:] < 1e-3)  # the joints that never move within an episode
    with pytest.raises(DiagnoseError, match="beyond"):
        open_loop(StatePlusOne(), dataset, horizon=6)  # the chunk holds 4 actions
    with pytest.raises(DiagnoseError, match="no frames"):
        open_loop(StatePlusOne(), dataset, horizon=12)


def test_a_dataset_the_policy_cannot_read_says_why(dataset: Path, tmp_path: Path) -> None:
    class NeedsWrist(StatePlusOne):
        cameras = ("wrist", "side")

    with pytest.raises(DiagnoseError, match=r"no camera \['side'\]"):
        open_loop(NeedsWrist(), dataset)
    with pytest.raises(DiagnoseError, match="not a LeRobot dataset"):
        open_loop(StatePlusOne(), tmp_path)
    with pytest.raises(DiagnoseError, match=r"no episode \[7\]"):
        open_loop(StatePlusOne(), dataset, episodes=[7])


@pytest.mark.slow
def test_the_cli_writes_the_plot_for_a_tiny_smolvla(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "diag.png"
    args = ["diagnose", "--policy", "tiny", "--dataset", str(dataset), "--out", str(out)]
    cli = [*args, "--stride", "4", "--inference", "stock", "--horizon", "2", "--json"]
    assert main(cli) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["frames"] == 6 and report["horizon"] == 2  # frames 0, 4, 8 have 2 after
    assert np.isfinite(report["normalised_error"])
    assert set(report["joint_error"]) >= {"shoulder_pan.pos", "gripper.pos"}
    assert out.is_file() and out.stat().st_size > 10_000
    assert main(["diagnose", "--policy", "tiny", "--dataset", str(tmp_path)]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err
