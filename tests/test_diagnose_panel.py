"""The open-loop check under the Policy list, on a live viser server: it runs the chosen policy
on a recorded dataset and shows the normalised error per joint and predicted against recorded
for the chosen joint; a policy with its units wrong shows a large error, one that returns NaN
or throws is reported as broken, and the scripted expert or a missing dataset is refused with
what to do. The running policy is never touched."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import viser

from app.classroom.gate import Gate
from app.ui.panels.diagnose import DiagnoseView
from app.ui.panels.finetune import FinetunePanel
from policy.features import FEATURE_NAMES
from policy.types import ActionChunk, Observation, Policy
from scenes.env import TabletopEnv
from tests.test_diagnose import StatePlusOne
from tests.test_train_offline import write_dataset

Messages = list[tuple[str, str]]


@pytest.fixture
def panel(finetune_panel: tuple[FinetunePanel, Messages]) -> tuple[FinetunePanel, Messages]:
    return finetune_panel  # tests/conftest.py


def _finish(view: DiagnoseView) -> None:
    assert view.wait(timeout_s=300.0), "the open-loop check did not finish"


def test_without_a_dataset_the_check_says_what_to_do(panel) -> None:
    p, messages = panel
    assert p.diagnose.dataset.options == ("(no dataset yet: record or generate demos)",)
    assert p.diagnose.start() is False
    assert "Record or generate demos first" in p.diagnose.result.content
    assert messages[-1][0] == "warning"


def test_the_scripted_expert_is_refused_with_a_reason(panel) -> None:
    p, messages = panel
    write_dataset(p.data_dir, "demos", episodes=2, ticks=12)
    p.refresh()
    assert p.diagnose.dataset.options == ("demos (2 ep)",)
    p.policy.value = "scripted (expert)"
    assert p.diagnose.start() is True
    _finish(p.diagnose)
    assert "reads the sim's cube poses" in p.diagnose.result.content
    assert "choose a learned policy" in messages[-1][1]


def test_a_steps_ahead_out_of_range_is_refused_with_a_reason(panel) -> None:
    p, messages = panel
    write_dataset(p.data_dir, "demos", episodes=2, ticks=12)
    p.refresh()
    p.policy.value = "tiny (random SmolVLA)"
    p.diagnose.horizon.value = 1000  # set by the server: the inbound filter never saw it
    assert p.diagnose.start() is False
    assert "must be within" in p.diagnose.result.content
    assert messages[-1][0] == "warning"


@pytest.mark.slow
def test_a_tiny_smolvla_from_the_policy_list_is_checked_and_plotted(panel) -> None:
    """The real path: the Policy list's `tiny` SmolVLA (built offline), lerobot's stock path,
    a real LeRobot dataset; the running policy stays the expert."""
    p, messages = panel
    write_dataset(p.data_dir, "demos", episodes=2, ticks=12)
    p.refresh()
    running = p.runtime.policy
    p.policy.value = "tiny (random SmolVLA)"
    p.diagnose.horizon.value = 2
    assert p.diagnose.start() is True
    _finish(p.diagnose)
    text = p.diagnose.result.content
    assert "tiny (random SmolVLA)" in text and "2 steps ahead" in text, text
    assert "over 4 frames" in text  # frames 0, 5 of each 12-frame episode have 2 after them
    assert all(f"| {name} |" in text for name in FEATURE_NAMES)
    assert p.diagnose.bar.value == pytest.approx(100.0)
    x, recorded, predicted = p.diagnose.plot.data
    assert len(x) == len(recorded) == len(predicted) == 4
    assert np.all(np.isfinite(predicted))
    assert p.runtime.policy is running  # its own copy was checked
    assert messages[-1][0] == "info" and "normalised error" in messages[-1][1]


def _view(
    server: viser.ViserServer, dataset: Path, policy: Callable[[], Policy]
) -> tuple[DiagnoseView, Messages]:
    messages: Messages = []
    env = TabletopEnv()
    view = DiagnoseView(
        server,
        Gate.open(server),
        lambda lvl, text: messages.append((lvl, text)),
        env.model,
        lambda: ("my policy", "spec"),
        load=lambda spec: policy(),
    )
    view.set_datasets({"demos (2 ep)": dataset})
    return view, messages


def test_wrong_units_show_a_large_error_and_the_joint_choice_redraws(
    server: viser.ViserServer, tmp_path: Path
) -> None:
    dataset = write_dataset(tmp_path, "demos", episodes=2, ticks=12)
    view, _ = _view(server, dataset, StatePlusOne)
    assert view.start()
    _finish(view)
    assert "normalised error **0.00**" in view.result.content
    x, recorded, predicted = view.plot.data
    assert np.allclose(predicted, recorded) and view.plot.title.startswith("shoulder_pan.pos")

    view, _ = _view(server, dataset, lambda: StatePlusOne(radians=True))
    assert view.start()
    _finish(view)
    error = float(view.result.content.split("normalised error **")[1].split("**")[0])
    assert error > 1.0, view.result.content
    view.joint.value = "gripper.pos"  # the gripper is in its own units in both
    deadline = time.monotonic() + 5.0
    while not view.plot.title.startswith("gripper.pos") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert view.plot.title == "gripper.pos [0..100]: error 0.00"


class Broken(StatePlusOne):
    def __init__(self, how: str) -> None:
        super().__init__()
        self.how = how

    def infer(self, obs: Observation) -> ActionChunk:
        if self.how == "raise":
            raise RuntimeError("the expert head is missing")
        chunk = super().infer(obs)
        return ActionChunk(chunk.start_timestep, np.full_like(chunk.actions, np.nan), obs.task)


def test_a_policy_that_returns_nan_or_throws_is_reported_and_a_second_check_runs(
    server: viser.ViserServer, tmp_path: Path
) -> None:
    dataset = write_dataset(tmp_path, "demos", episodes=2, ticks=12)
    view, messages = _view(server, dataset, lambda: Broken("nan"))
    assert view.start()
    _finish(view)
    assert "The policy failed:** ValueError: the policy returned NaN" in view.result.content
    assert messages[-1][0] == "error"

    view, messages = _view(server, dataset, lambda: Broken("raise"))
    assert view.start()
    _finish(view)
    assert "The policy failed:** RuntimeError: the expert head is missing" in view.result.content
    assert view.start(), "the view must be usable again after a policy threw"
    _finish(view)
