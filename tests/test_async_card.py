"""A checkpoint's card names the async settings it was measured at (threshold g, aggregate):
`eval`, the app and a hot swap run it at them unless told otherwise, a finetune from it passes
them on, and a card that names bad settings is refused with what is wrong."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from app.cli.main import main
from app.runtime.policy_runtime import PolicyRuntime
from policy.expert.scripted import ScriptedExpert
from policy.runtime.controller import AsyncConfig, recommended_async
from policy.smolvla.backend import SmolVLABackend
from policy.smolvla.checkpoint import (
    CheckpointError,
    read_async_settings,
    write_async_card,
)
from policy.smolvla.offline import build_random_pretrained
from scenes.env import TabletopEnv

CARD_SETTINGS = AsyncConfig(threshold=0.9, aggregate="latest_only")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random SmolVLA `pretrained_model` dir without a card."""
    root = tmp_path_factory.mktemp("tiny")
    return build_random_pretrained(root / "pm", "tiny", cache_dir=root)


@pytest.fixture
def carded(tiny: Path, tmp_path: Path) -> Path:
    """A copy of `tiny` whose card recommends g 0.9 and latest_only."""
    ckpt = tmp_path / "carded"
    shutil.copytree(tiny, ckpt)
    write_async_card(ckpt, CARD_SETTINGS, "a test checkpoint")
    return ckpt


def test_the_card_is_read_back_and_no_card_means_none(tiny: Path, carded: Path) -> None:
    assert read_async_settings(tiny) is None
    assert read_async_settings(carded) == CARD_SETTINGS
    card = json.loads((carded / "card.json").read_text())
    assert card["what"] == "a test checkpoint"  # what it is stays beside the settings


@pytest.mark.parametrize(
    ("block", "says"),
    [
        ({"threshold": 1.5}, r"threshold g must be in \[0, 1\], got 1.5"),
        ({"threshold": "high"}, "must be a number"),
        ({"threshold": True}, "must be a number"),
        ({"aggregate": "median"}, "valid names: weighted_average"),
        ({"g": 0.5}, "'async' must be an object with 'threshold'"),
        ([0.9], "'async' must be an object"),
    ],
)
def test_a_card_with_bad_settings_is_refused_with_what_is_wrong(
    tmp_path: Path, block: object, says: str
) -> None:
    (tmp_path / "card.json").write_text(json.dumps({"async": block}))
    with pytest.raises(CheckpointError, match=says):
        read_async_settings(tmp_path)
    (tmp_path / "card.json").write_text('{"async": {"threshold": NaN}}')  # Python's JSON reads it
    with pytest.raises(CheckpointError, match=r"\[0, 1\], got nan"):
        read_async_settings(tmp_path)
    (tmp_path / "card.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_async_settings(tmp_path)


def test_eval_fills_the_settings_left_out_from_the_card_else_the_defaults(
    carded: Path, tiny: Path
) -> None:
    import argparse

    from app.cli.evaluate import _resolve_async

    def resolved(ckpt: Path, threshold: float | None = None) -> tuple:
        args = argparse.Namespace(threshold=threshold, aggregate=None)
        _resolve_async(args, SmolVLABackend.load(ckpt, fast=None))
        return args.threshold, args.aggregate, args.async_from

    assert resolved(carded) == (0.9, "latest_only", {"threshold": "card", "aggregate": "card"})
    assert resolved(carded, 0.5)[:2] == (0.5, "latest_only")
    assert resolved(tiny) == (  # SmolVLA's own defaults
        0.7,
        "weighted_average",
        {"threshold": "default", "aggregate": "default"},
    )


@pytest.mark.slow
def test_eval_says_which_settings_it_ran_at_and_where_they_came_from(
    carded: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # synchronous (a chunk per 50 ticks) to keep a random policy's full-length episode short
    rc = main(["eval", "--task", "pick_place(red)", "--episodes", "1", "--policy", str(carded),
               "--inference", "stock", "--threshold", "0", "--json"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out.strip().splitlines()[-1])
    assert (s["threshold"], s["aggregate"]) == (0.0, "latest_only")
    assert s["async_from"] == {"threshold": "flag", "aggregate": "card"}
    assert "sync (flag), latest_only (card)" in out  # the table's first line


def test_a_hot_swap_takes_the_settings_the_new_policy_names(tiny: Path, carded: Path) -> None:
    env = TabletopEnv()
    runtime = PolicyRuntime(env.model, ScriptedExpert(env.model), AsyncConfig())
    try:
        runtime.controller.set_threshold(0.4)  # the user's choice, for a policy without a card
        runtime.swap_policy(SmolVLABackend.load(tiny, fast=None))
        assert runtime.controller.config.threshold == 0.4
        runtime.swap_policy(SmolVLABackend.load(carded, fast=None))
        assert recommended_async(runtime.policy) == CARD_SETTINGS
        assert runtime.controller.config == CARD_SETTINGS
        assert runtime.status().aggregate == "latest_only"
    finally:
        runtime.close()


def test_the_playground_starts_with_the_policys_settings_and_shows_a_swap(
    carded: Path, tiny: Path, tmp_path: Path
) -> None:
    from app.ui.playground import Playground, ServeConfig

    config = ServeConfig(port=0, policy=str(carded), inference="stock", data_dir=tmp_path / "d")
    app = Playground(config)
    try:
        app.start()
        panel = app.panel
        assert app.runtime.controller.config == CARD_SETTINGS
        assert (panel.g_slider.value, panel.agg.value) == (0.9, "latest_only")
        panel.g_slider.value = 0.5  # as a user sets g (the slider's callback runs)
        assert app.runtime.controller.config.threshold == 0.5
        app.runtime.swap_policy(SmolVLABackend.load(tiny, fast=None))  # no card: g stays
        panel.refresh()
        assert panel.g_slider.value == 0.5 and app.runtime.controller.config.threshold == 0.5
        app.runtime.swap_policy(SmolVLABackend.load(carded, fast=None))
        panel.refresh()  # the widgets show the settings the swapped-in policy brought
        assert (panel.g_slider.value, panel.agg.value) == (0.9, "latest_only")
        assert app.runtime.controller.config == CARD_SETTINGS
        assert "overlaps replaced" in panel.counters.content  # latest_only averages nothing
        panel.agg.value = "weighted_average"  # as a user picks another aggregate
        panel.refresh()
        assert "overlaps aggregated" in panel.counters.content
    finally:
        app.stop()
