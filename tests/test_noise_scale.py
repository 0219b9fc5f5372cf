"""A checkpoint's card may name the scale of the flow-matching noise its chunks start from (the
starter's: 0, every chunk from the noise's mean): the backend samples at it, `eval` runs at it
unless told otherwise and says where it came from, a finetune from the checkpoint passes it on,
and a card or a flag with a bad scale is refused with what is wrong."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from policy.runtime.controller import AsyncConfig
from policy.smolvla.backend import SmolVLABackend
from policy.smolvla.checkpoint import CheckpointError, read_noise_scale, write_async_card
from policy.smolvla.offline import build_random_pretrained
from policy.types import Observation
from tests.test_train_offline import synthetic_images


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random SmolVLA `pretrained_model` dir without a card."""
    root = tmp_path_factory.mktemp("tiny")
    return build_random_pretrained(root / "pm", "tiny", cache_dir=root)


@pytest.fixture
def deterministic(tiny: Path, tmp_path: Path) -> Path:
    """A copy of `tiny` whose card names noise scale 0 (and no async settings)."""
    ckpt = tmp_path / "deterministic"
    shutil.copytree(tiny, ckpt)
    write_async_card(ckpt, None, "a test checkpoint", noise_scale=0.0)
    return ckpt


def _obs() -> Observation:
    state = np.array([0.0, 10.0, -20.0, 5.0, 0.0, 30.0])  # SO-100 units
    return Observation(0, state, "put the red cube in the bin", synthetic_images(0))


def test_the_card_names_the_scale_and_the_backend_samples_at_it(
    tiny: Path, deterministic: Path
) -> None:
    assert read_noise_scale(tiny) is None
    assert read_noise_scale(deterministic) == 0.0
    card = json.loads((deterministic / "card.json").read_text())
    assert "async" not in card  # only what was given is written
    plain = SmolVLABackend.load(tiny, fast=None)
    assert (plain.noise_scale, plain.noise_from_card) == (1.0, False)
    sampled = [plain.infer(_obs()).actions for _ in range(2)]
    assert not np.array_equal(sampled[0], sampled[1])  # lerobot's sampling: a new draw each
    policy = SmolVLABackend.load(deterministic, fast=None)
    assert (policy.noise_scale, policy.noise_from_card) == (0.0, True)
    chunks = [policy.infer(_obs()).actions for _ in range(2)]
    np.testing.assert_array_equal(chunks[0], chunks[1])  # same view, same chunk
    assert not np.array_equal(chunks[0], sampled[0])


@pytest.mark.parametrize(
    ("block", "says"),
    [
        ({"noise_scale": 1.5}, r"\[0, 1\], got 1.5"),
        ({"noise_scale": -0.1}, r"\[0, 1\], got -0.1"),
        ({"noise_scale": "low"}, "must be a number"),
        ({"noise_scale": True}, "must be a number"),
        ({"scale": 0}, "'sampling' must be an object with 'noise_scale'"),
        ([0], "'sampling' must be an object"),
    ],
)
def test_a_card_with_a_bad_scale_is_refused_with_what_is_wrong(
    tmp_path: Path, block: object, says: str
) -> None:
    (tmp_path / "card.json").write_text(json.dumps({"sampling": block}))
    with pytest.raises(CheckpointError, match=says):
        read_noise_scale(tmp_path)
    (tmp_path / "card.json").write_text('{"sampling": {"noise_scale": NaN}}')
    with pytest.raises(CheckpointError, match=r"got nan"):
        read_noise_scale(tmp_path)


def test_eval_takes_the_flag_else_the_card_else_lerobots_sampling(
    tiny: Path, deterministic: Path
) -> None:
    from app.cli.evaluate import _resolve_noise

    def resolved(ckpt: Path, flag: float | None = None) -> tuple:
        args = argparse.Namespace(noise_scale=flag, policy=str(ckpt))
        policy = SmolVLABackend.load(ckpt, fast=None)
        _resolve_noise(args, policy)
        assert policy.noise_scale == args.noise_scale  # what ran is what is reported
        return args.noise_scale, args.noise_from

    assert resolved(deterministic) == (0.0, "card")
    assert resolved(deterministic, 0.5) == (0.5, "flag")
    assert resolved(tiny) == (1.0, "default")


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (
            ["--noise-scale", "2"],
            "--noise-scale: the noise scale must be a number in [0, 1], got 2.0",
        ),
        (["--noise-scale", "nan"], "got nan"),
        (["--noise-scale", "0", "--policy", "scripted"], "applies to a SmolVLA policy"),
    ],
)
def test_eval_refuses_a_bad_noise_scale_with_what_is_wrong(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["eval", "--task", "pick_place(red)", "--episodes", "1", *argv])
    assert rc != 0
    err = capsys.readouterr().err
    assert says in err, err


@pytest.mark.slow
def test_eval_reports_the_scale_it_ran_at(
    deterministic: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["eval", "--task", "pick_place(red)", "--episodes", "1", "--inference", "stock",
            "--threshold", "0", "--json"]  # fmt: skip
    rc = main([*argv, "--policy", str(deterministic)])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out.strip().splitlines()[-1])
    assert (s["noise_scale"], s["noise_from"]) == (0.0, "card")
    assert any(line.endswith("noise scale 0 (card)") for line in out.splitlines())  # the header


def test_writing_a_card_keeps_what_it_had(deterministic: Path) -> None:
    settings = AsyncConfig(threshold=0.9, aggregate="latest_only")
    write_async_card(deterministic, settings, "ignored: the card has its own")
    card = json.loads((deterministic / "card.json").read_text())
    assert card["sampling"] == {"noise_scale": 0.0} and card["async"]["threshold"] == 0.9
    assert card["what"] == "a test checkpoint"


def test_the_policy_panel_shows_the_scale_the_policy_samples_at(
    deterministic: Path, tmp_path: Path
) -> None:
    from app.ui.playground import Playground, ServeConfig

    config = ServeConfig(port=0, policy=str(deterministic), inference="stock",
                         data_dir=tmp_path / "d")  # fmt: skip
    app = Playground(config)
    try:
        app.start()
        app.panel.refresh()
        assert "noise scale 0" in app.panel.counters.content
        app.runtime.policy.noise_scale = 1.0  # as `eval --noise-scale 1` would set it
        app.panel.refresh()
        assert "noise scale 1" in app.panel.counters.content
    finally:
        app.stop()
