"""Blend with the starter, under the Policy list, on a live viser server: the chosen finetune is
blended at the chosen share into a new run that the Policy list offers and selects; a second
blend at that share, a built-in policy, another robot's stats and a share that is not a number
are refused with what to do, and nothing already saved is changed or left half-written."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from app.ui.panels.finetune import FinetunePanel
from policy.smolvla.blend import WEIGHTS
from policy.smolvla.starter import starter_checkpoint

Messages = list[tuple[str, str]]
CKPT = Path("checkpoints", "last", "pretrained_model")


@pytest.fixture
def panel(finetune_panel: tuple[FinetunePanel, Messages]) -> tuple[FinetunePanel, Messages]:
    return finetune_panel  # tests/conftest.py


def finetune_run(data_dir: Path, name: str, action_shift: float = 0.0) -> Path:
    """A run dir laid out as `finetune` writes it, holding the starter with every weight moved
    by 1% (and, with `action_shift`, other action stats: a finetune on its demos' stats)."""
    ckpt = data_dir / "runs" / name / CKPT
    shutil.copytree(starter_checkpoint(data_dir.parent / "cache"), ckpt)
    weights = load_file(str(ckpt / WEIGHTS))
    save_file({k: v * 1.01 for k, v in weights.items()}, str(ckpt / WEIGHTS))
    if action_shift:
        post = ckpt / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
        stats = load_file(str(post))
        stats["action.mean"] = stats["action.mean"] + action_shift
        save_file(stats, str(post))
    return ckpt.parents[2]


def _finish(p: FinetunePanel) -> None:
    assert p.blend.wait(timeout_s=120.0), "the blend did not finish"


def test_a_finetune_is_blended_into_a_new_run_that_the_policy_list_selects(panel) -> None:
    p, messages = panel
    run = finetune_run(p.data_dir, "ft")
    p.refresh()
    p.policy.value = "checkpoint: runs/ft"
    p.blend.share.value = 0.25
    assert p.blend.start() is True
    _finish(p)
    assert "**ft-blend25**: 0.25 of checkpoint: runs/ft, 0.75 of the starter" in (
        p.blend.result.content
    )
    assert "checkpoint: runs/ft-blend25" in p.policy.options
    assert p.policy.value == "checkpoint: runs/ft-blend25"  # ready for Quick evaluation
    assert messages[-1] == ("info", "Blend written: ft-blend25")
    tuned = load_file(str(run / CKPT / WEIGHTS))
    blend = load_file(str(p.data_dir / "runs" / "ft-blend25" / CKPT / WEIGHTS))
    name = next(iter(tuned))
    torch.testing.assert_close(blend[name], tuned[name] * (0.25 + 0.75 / 1.01))

    before = (p.data_dir / "runs" / "ft-blend25" / CKPT / WEIGHTS).read_bytes()
    p.policy.value = "checkpoint: runs/ft"
    assert p.blend.start() is False  # the same share again: refused, the first one kept
    assert "already blended at this share: choose ft-blend25" in p.blend.result.content
    assert (p.data_dir / "runs" / "ft-blend25" / CKPT / WEIGHTS).read_bytes() == before


def test_built_in_policies_and_bad_shares_are_refused(panel) -> None:
    p, messages = panel
    for label in ("scripted (expert)", "starter (SmolVLA trained here)"):
        p.policy.value = label
        assert p.blend.start() is False
        assert "is not a finetune: choose a checkpoint trained from the starter" in (
            p.blend.result.content
        )
        assert messages[-1][0] == "warning"
    finetune_run(p.data_dir, "ft")
    p.refresh()
    p.policy.value = "checkpoint: runs/ft"
    p.blend.share.value = float("nan")
    assert p.blend.start() is False
    assert "must be a finite number" in p.blend.result.content
    assert sorted(d.name for d in (p.data_dir / "runs").iterdir()) == ["ft"]


def test_a_finetune_on_other_stats_is_refused_and_leaves_nothing_behind(panel) -> None:
    p, messages = panel
    finetune_run(p.data_dir, "other", action_shift=10.0)
    p.refresh()
    p.policy.value = "checkpoint: runs/other"
    assert p.blend.start() is True
    _finish(p)
    assert "**Not blended:**" in p.blend.result.content
    assert "other stats" in p.blend.result.content and messages[-1][0] == "warning"
    assert sorted(d.name for d in (p.data_dir / "runs").iterdir()) == ["other"]
    assert p.blend.start() is True, "the view must be usable again after a refusal"
    _finish(p)
