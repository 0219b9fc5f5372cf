"""The finetune panel on a live viser server: refusals are shown, a finetune runs to the end,
its checkpoint joins the policy list, is evaluated and can be swapped into the runtime."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import viser

from app.runtime.policy_runtime import PolicyRuntime
from app.ui.panels.finetune import FinetunePanel
from policy.data.writer import DatasetWriter
from policy.expert.scripted import ScriptedExpert
from policy.runtime.controller import AsyncConfig
from policy.smolvla.checkpoint import BLENDED
from scenes.env import TabletopEnv
from tests.test_train_offline import synthetic_images


@pytest.fixture
def panel_env(tmp_path: Path):
    data = tmp_path / "data"
    data.mkdir()
    env = TabletopEnv()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    runtime = PolicyRuntime(env.model, ScriptedExpert(env.model), AsyncConfig())
    messages: list[tuple[str, str]] = []
    panel = FinetunePanel(
        server,
        runtime,
        data,
        lambda lvl, text: messages.append((lvl, text)),
    )
    try:
        yield panel, data, messages, runtime
    finally:
        runtime.close()
        server.stop()


def _wait(cond, messages: list[tuple[str, str]], timeout_s: float = 600.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out; messages: {messages}"
        assert not [m for m in messages if m[0] == "error"], messages
        time.sleep(0.2)


def _write_demos(data: Path, name: str, episodes: int = 2, ticks: int = 50) -> None:
    """A tiny dataset whose task is one the scene can evaluate (pick_place(red))."""
    writer = DatasetWriter(data, name)
    for ep in range(episodes):
        frames = []
        for t in range(ticks):
            state = np.array([t, -t, 2 * t, 0, 5, 50 + ep], np.float32)  # SO-100 units
            frames.append((state, state + 1.0, synthetic_images(t)))
        writer.write_episode(frames, "put the red cube in the bin")


def test_start_without_datasets_is_refused(panel_env) -> None:
    panel, _, messages, _ = panel_env
    assert panel.base.options[0].startswith("starter")  # few-shot from it is the default
    assert "lerobot/smolvla_base" not in panel.base.options  # HF_HUB_OFFLINE=1 in tests
    panel._start()
    assert messages[-1][0] == "warning" and "Tick at least one dataset" in messages[-1][1]


def test_the_starter_and_pretrain_bases_are_offered_with_their_recipes(panel_env) -> None:
    from policy.smolvla.offline import build_random_pretrained
    from policy.train.recipe import DEFAULT, FEW_SHOT, PRETRAINED

    panel, data, messages, _ = panel_env
    build_random_pretrained(data / "pv" / "pretrained_model", "small")
    (data / "pv" / "pretrain.json").write_text("{}")
    (data / "half").mkdir()  # a pretrain that never finished: no base offered
    (data / "half" / "pretrain.json").write_text("{}")
    panel.refresh()
    assert [o for o in panel.base.options if o.startswith("pretrained:")] == ["pretrained: pv"]
    assert panel.base.value.startswith("starter")
    assert (panel.steps.value, panel.batch.value) == (FEW_SHOT.steps, FEW_SHOT.batch_size)
    minutes = round(FEW_SHOT.expected_wall_s(FEW_SHOT.steps, FEW_SHOT.batch_size) / 60)
    assert f"about {minutes} min" in panel.expected.content
    panel.base.value = "pretrained: pv"
    assert (panel.steps.value, panel.batch.value) == (PRETRAINED.steps, PRETRAINED.batch_size)
    minutes = round(PRETRAINED.expected_wall_s(PRETRAINED.steps, PRETRAINED.batch_size) / 60)
    assert f"about {minutes} min" in panel.expected.content
    assert panel._bases["pretrained: pv"] == str(data / "pv" / "pretrained_model")
    panel.base.value = "starter (SmolVLA trained here)"  # few-shot from the shipped starter
    assert panel._bases[panel.base.value] == "starter"
    assert panel.steps.value == FEW_SHOT.steps
    assert FEW_SHOT.expected_wall_s(FEW_SHOT.steps, FEW_SHOT.batch_size) <= 600
    panel.base.value = "tiny (offline, from scratch)"  # tiny: its recipe
    assert panel.steps.value == DEFAULT.steps
    minutes = round(DEFAULT.expected_wall_s(DEFAULT.steps, DEFAULT.batch_size) / 60)
    assert f"about {minutes} min" in panel.expected.content
    assert not messages


@pytest.mark.slow
def test_finetune_from_the_panel_then_use_and_evaluate(panel_env, monkeypatch) -> None:
    import policy.train.job as finetune

    panel, data, messages, runtime = panel_env
    monkeypatch.setattr(finetune, "DEFAULT_CACHE", data.parent / "cache")
    _write_demos(data, "demos")
    panel.refresh()
    assert list(panel._ds_boxes) == ["demos"] and panel._ds_boxes["demos"].value
    panel.steps.value, panel.batch.value, panel.eval_episodes.value = 3, 2, 1
    panel._start()
    assert panel.job is not None, messages
    _wait(lambda: panel.job.progress().finished, messages)
    p = panel.job.progress()
    assert p.state == "done", (p.error, messages)
    assert p.checkpoint == panel.job.request.out_dir / BLENDED  # the recipe's blend, the policy
    _wait(lambda: any("blended with the starter" in text for _, text in messages), messages)
    _wait(lambda: any(o.startswith("checkpoint: runs/") for o in panel.policy.options), messages)
    new = next(label for label in panel.policy.options if label.startswith("checkpoint: runs/"))
    assert panel.policy.value == new
    assert panel.bar.value == pytest.approx(100.0)
    # the automatic quick evaluation reports a success rate for the new checkpoint
    _wait(lambda: "successes" in panel.eval_result.content, messages)
    assert new in panel.eval_result.content
    _wait(lambda: not panel._busy.locked(), messages)
    panel._background(panel._use, new)
    _wait(lambda: runtime.policy.name != "scripted", messages, 300)
    assert runtime.policy.chunk_size == 50
    assert not [m for m in messages if m[0] == "error"], messages
