"""`diagnose --task`: does a policy's first chunk follow the layout? The scripted expert does
(spread 1, correlation 1); a policy that heads for one place whatever the images show scores
a spread of 0; the CLI runs it on a real (tiny) SmolVLA and refuses too few layouts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli.main import main
from app.runtime.sensitivity import layout_sensitivity
from policy.expert.scripted import ScriptedExpert
from policy.types import ActionChunk, Observation
from scenes.env import TabletopEnv
from scenes.tasks import TaskSpec

SEEDS = range(5000, 5005)


class OnePlace:
    """Ignores the images: always the same chunk towards one pose (SO-100 units)."""

    name, chunk_size, cameras, needs_cubes = "one place", 50, ("top",), False

    def infer(self, obs: Observation) -> ActionChunk:
        target = np.array([10.0, -20.0, 30.0, 40.0, 0.0, 20.0])
        return ActionChunk(obs.timestep, np.tile(target, (self.chunk_size, 1)), obs.task)

    def reset(self) -> None:
        pass


def test_the_expert_follows_the_layout_and_a_blind_policy_does_not() -> None:
    task = TaskSpec.parse("pick_place(red)").build()
    expert = layout_sensitivity(ScriptedExpert(TabletopEnv().model), task, SEEDS)
    assert np.allclose(expert.spread[:5], 1.0, atol=0.1), expert.spread
    assert (expert.correlation[:5] > 0.95).all()
    assert np.isnan(expert.spread[5])  # the gripper is open at step 30 on every layout
    blind = layout_sensitivity(OnePlace(), task, SEEDS)
    assert np.allclose(blind.spread[:5], 0.0) and blind.summary()["mean_arm_spread"] == 0.0


def test_diagnose_task_on_a_tiny_smolvla(capsys: pytest.CaptureFixture) -> None:
    args = ["diagnose", "--policy", "tiny", "--task", "pick_place(blue)", "--layouts", "3"]
    assert main([*args, "--inference", "stock", "--json"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["layouts"] == 3 and summary["horizon"] == 30
    assert set(summary["spread"]) >= {"shoulder_pan.pos", "gripper.pos"}
    assert "of the expert's over 3 layouts" in out


def test_diagnose_task_refuses_too_few_layouts(capsys: pytest.CaptureFixture) -> None:
    assert main(["diagnose", "--policy", "tiny", "--task", "pick_place", "--layouts", "2"]) != 0
    assert "--layouts must be at least 3" in capsys.readouterr().err
