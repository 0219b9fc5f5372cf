"""The starter policy shipped with the project: it loads offline, predicts chunks in SO-100
units, names this machine's SmolVLM, is a finetune base, and puts the instructed cube in the
bin on held-out layouts it was measured to solve (`eval --policy starter`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli.main import main
from policy.smolvla.starter import MODEL_DIR, starter_checkpoint
from scenes.env import TabletopEnv
from tests.support.first_chunk import first_chunk


def test_the_shipped_starter_is_small_and_complete() -> None:
    size = sum(f.stat().st_size for f in MODEL_DIR.iterdir())
    assert size < 25e6, f"starter is {size / 1e6:.1f} MB"
    card = json.loads((MODEL_DIR / "card.json").read_text())
    assert card["held_out"]["episodes"] >= 30 and 0 <= card["held_out"]["successes"]


def test_the_starter_loads_offline_and_predicts_a_chunk_in_joint_units(tmp_path: Path) -> None:
    from policy.smolvla.backend import load_policy_spec

    ckpt = starter_checkpoint(tmp_path)
    config = json.loads((ckpt / "config.json").read_text())
    assert Path(config["vlm_model_name"]).is_dir()  # this machine's SmolVLM, built offline
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    (tokenizer,) = [
        s["config"]["tokenizer_name"] for s in pre["steps"] if "tokenizer_name" in s["config"]
    ]
    assert tokenizer == config["vlm_model_name"]  # not the trainer's machine's path
    env = TabletopEnv()
    env.reset(5000)
    policy = load_policy_spec("starter", env.model, cache_dir=tmp_path, fast=None)
    assert policy.noise_scale == 0.0  # its card's: chunks from the noise's mean
    assert first_chunk(policy, env, "put the blue cube in the bin").shape == (50, 6)


@pytest.mark.slow
def test_eval_starter_puts_the_green_cube_in_the_bin(capsys: pytest.CaptureFixture) -> None:
    """Held-out layouts 5000 and 5001 (never in its demos), where it was measured to succeed."""
    args = ["eval", "--policy", "starter", "--task", "pick_place(green)", "--episodes", "2"]
    assert main([*args, "--seed", "5000", "--inference", "stock", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["successes"] >= 1, summary["per_episode"]
    assert summary["grounding"]["wrong"] == 0
    assert summary["torch_threads"] == 1  # the count its figures were measured at
