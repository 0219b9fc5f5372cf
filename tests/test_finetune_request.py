"""What a finetune is asked to train (`policy.train.request.FinetuneRequest`), checked before
anything runs: refused values, and the defaults resolved against the base (recipe, lr, which
normalisation stats)."""

from __future__ import annotations

from pathlib import Path

import pytest

from policy.train.data import FinetuneError
from policy.train.request import FinetuneRequest


@pytest.mark.parametrize("lr", [0.0, -1e-4, float("nan"), 2.0])
def test_a_bad_learning_rate_is_refused(tmp_path: Path, lr: float) -> None:
    with pytest.raises(FinetuneError, match="learning rate"):
        FinetuneRequest((tmp_path / "d",), "tiny", 5, 2, tmp_path / "run", lr=lr)


def test_finetune_gives_a_pretrain_base_its_recipe(tmp_path: Path) -> None:
    """`finetune --policy OUT/pretrained_model` (or OUT) runs the steps the panel offers for
    that base; another checkpoint gets the default recipe."""
    from policy.train.recipe import DEFAULT, FEW_SHOT, PRETRAINED, recipe_for

    (tmp_path / "pv" / "pretrained_model").mkdir(parents=True)
    (tmp_path / "pv" / "pretrain.json").write_text("{}")
    (tmp_path / "run" / "pretrained_model").mkdir(parents=True)
    assert recipe_for(str(tmp_path / "pv" / "pretrained_model")) is PRETRAINED
    assert recipe_for(str(tmp_path / "pv")) is PRETRAINED
    assert recipe_for(str(tmp_path / "run" / "pretrained_model")) is DEFAULT
    assert recipe_for("starter") is FEW_SHOT and recipe_for("tiny") is DEFAULT


def test_which_stats_a_finetune_normalises_with_by_default_and_what_is_refused(
    tmp_path: Path,
) -> None:
    """A base that learned actions here keeps its stats; from scratch, the Hub or a pretrain
    output the demos' are used (lerobot's choice); asking a base with no stats of its own to
    keep them is refused with why."""

    def norm(policy: str, **kw) -> str:
        request = FinetuneRequest((Path("d"),), policy, 1, 1, tmp_path / "o", **kw)
        return request.resolved_norm_stats

    assert norm("starter") == norm(str(tmp_path / "run")) == "base"
    assert norm("tiny") == norm("small") == norm("lerobot/smolvla_base") == "demos"
    (tmp_path / "pre" / "pretrained_model").mkdir(parents=True)
    (tmp_path / "pre" / "pretrain.json").write_text("{}")
    assert norm(str(tmp_path / "pre")) == "demos"
    assert norm("starter", norm_stats="demos") == "demos"
    for policy in ("tiny", "lerobot/smolvla_base"):
        with pytest.raises(FinetuneError, match="no local stats to keep"):
            norm(policy, norm_stats="base")
    with pytest.raises(FinetuneError, match="norm_stats must be one of"):
        norm("starter", norm_stats="mine")


def test_the_starter_finetunes_at_its_few_shot_lr_unless_told() -> None:
    """The starter's config keeps the 3e-4 it was trained at; its few-shot recipe passes 1e-4
    (which kept 31 of 50 pick_place layouts against 24 at 3e-4, and taught zone(red) 23/50
    against 10/50); a PATH keeps its own, a scratch base gets its recipe's from `base_args`."""
    from policy.train.recipe import FEW_SHOT

    def lr(policy: str, **kw) -> float | None:
        return FinetuneRequest((Path("d"),), policy, 1, 1, Path("o"), **kw).resolved_lr

    assert FEW_SHOT.lr == 1e-4 and lr("starter") == FEW_SHOT.lr
    assert lr("starter", lr=3e-4) == 3e-4
    assert lr("tiny") is None and lr("/some/run") is None


def test_the_blend_with_the_base_defaults_to_the_recipe_and_bad_shares_are_refused(
    tmp_path: Path,
) -> None:
    """From the starter the run's policy is the few-shot recipe's blend with it; any other base
    gets none unless asked; a share that is not in [0, 1], or a blend with a base that has no
    local weights, is refused before anything runs."""
    from policy.train.recipe import FEW_SHOT

    def request(policy: str, **kw) -> FinetuneRequest:
        return FinetuneRequest((tmp_path / "d",), policy, 5, 2, tmp_path / "run", **kw)

    assert 0 < FEW_SHOT.blend < 1
    assert request("starter").resolved_blend == FEW_SHOT.blend
    assert request("starter", blend=1.0).resolved_blend == 1.0
    assert request(str(tmp_path / "ckpt")).resolved_blend == 1.0
    assert request(str(tmp_path / "ckpt"), blend=0.5).resolved_blend == 0.5
    assert request("tiny").resolved_blend == 1.0
    for share in (float("nan"), -0.1, 1.5):
        with pytest.raises(FinetuneError, match=r"blend must be in \[0, 1\]"):
            request("starter", blend=share)
    for base in ("tiny", "lerobot/smolvla_base"):
        with pytest.raises(FinetuneError, match="no local weights to blend with"):
            request(base, blend=0.75)
