"""`smolvla-playground blend`: a finetune's weights mixed with its base's. The blend is the
weighted mean of the two (0 = the base, 1 = the finetune), loads as a policy that predicts
chunks in joint units, keeps the finetune's card settings, and is refused, with nothing
written, when the two checkpoints do not fit together."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from app.cli.main import main
from policy.smolvla.blend import WEIGHTS, blend_checkpoints
from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch
from policy.smolvla.starter import starter_checkpoint
from scenes.env import TabletopEnv
from tests.support.first_chunk import first_chunk

POST = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The starter (a loadable copy) and a 'finetune' of it: the same files, every weight moved
    by a seeded random step of about 5% of its scale, as a short finetune moves it."""
    root = tmp_path_factory.mktemp("blend")
    base = starter_checkpoint(root / "cache")
    tuned = root / "tuned"
    shutil.copytree(base, tuned)
    gen = torch.Generator().manual_seed(0)
    weights = load_file(str(base / WEIGHTS))
    moved = {
        k: v
        + 0.05 * (v.std() if v.numel() > 1 else v.abs() + 1) * torch.randn(v.shape, generator=gen)
        for k, v in weights.items()
    }
    save_file(moved, str(tuned / WEIGHTS))
    return base, tuned


def test_the_blend_is_the_weighted_mean_and_its_ends_are_the_two(
    pair: tuple[Path, Path], tmp_path: Path
) -> None:
    base, tuned = pair
    a, b = load_file(str(base / WEIGHTS)), load_file(str(tuned / WEIGHTS))
    for share, want in ((0.0, a), (1.0, b)):
        got = load_file(
            str(blend_checkpoints(base, tuned, share, tmp_path / f"a{share}") / WEIGHTS)
        )
        assert all(torch.equal(got[k], want[k]) for k in a)
    mid = load_file(str(blend_checkpoints(base, tuned, 0.25, tmp_path / "mid") / WEIGHTS))
    for k in a:
        torch.testing.assert_close(mid[k], 0.75 * a[k] + 0.25 * b[k])
    assert any(not torch.equal(mid[k], a[k]) for k in a)  # the finetune is in it


def test_the_blend_loads_keeps_the_card_settings_and_predicts_a_chunk(
    pair: tuple[Path, Path], tmp_path: Path
) -> None:
    from policy.smolvla.backend import load_policy_spec

    base, tuned = pair
    out = blend_checkpoints(base, tuned, 0.5, tmp_path / "blend")
    card = json.loads((out / "card.json").read_text())
    assert card["blend"] == {"base": str(base), "tuned": str(tuned), "share": 0.5}
    assert card["async"] == json.loads((base / "card.json").read_text())["async"]
    assert "held_out" not in card  # the starter's scores are not the blend's
    env = TabletopEnv()
    env.reset(5000)
    policy = load_policy_spec(str(out), env.model, cache_dir=tmp_path, fast=None)
    assert policy.noise_scale == 0.0
    assert first_chunk(policy, env, "put the red cube in the bin").shape == (50, 6)


def test_other_action_stats_are_refused_and_nothing_is_written(
    pair: tuple[Path, Path], tmp_path: Path
) -> None:
    base, tuned = pair
    other = tmp_path / "other_stats"
    shutil.copytree(tuned, other)
    stats = load_file(str(other / POST))
    stats["action.mean"] = stats["action.mean"] + 10.0  # trained with its demos' stats
    save_file(stats, str(other / POST))
    with pytest.raises(CheckpointMismatch, match="other stats"):
        blend_checkpoints(base, other, 0.5, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.tmp").exists()


def test_another_architecture_is_refused(pair: tuple[Path, Path], tmp_path: Path) -> None:
    base, tuned = pair
    other = tmp_path / "other_shape"
    shutil.copytree(tuned, other)
    weights = load_file(str(other / WEIGHTS))
    name = next(iter(weights))
    weights[name] = torch.zeros(3, 3)
    save_file(weights, str(other / WEIGHTS))
    with pytest.raises(CheckpointMismatch, match=name):
        blend_checkpoints(base, other, 0.5, tmp_path / "out")
    (other / WEIGHTS).write_bytes(b"not safetensors")
    with pytest.raises(CheckpointError, match="cannot read the weights"):
        blend_checkpoints(base, other, 0.5, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_cli_blends_with_the_starter_and_refuses_bad_input(
    pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    _, tuned = pair
    out = tmp_path / "blend"
    assert main(["blend", "--policy", str(tuned), "--out", str(out), "--share", "0.5"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert (out / WEIGHTS).is_file()
    before = (out / WEIGHTS).read_bytes()
    assert main(["blend", "--policy", str(tuned), "--out", str(out)]) == 2  # exists: kept
    assert "already exists" in capsys.readouterr().err
    assert (out / WEIGHTS).read_bytes() == before
    for share in ("nan", "1.5", "-0.1"):
        assert (
            main(["blend", "--policy", str(tuned), "--out", str(tmp_path / "x"), "--share", share])
            == 2
        )
        assert "share must be in [0, 1]" in capsys.readouterr().err
    assert main(["blend", "--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "y")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_run_resolves_to_its_blend_and_a_blend_is_re_blended_from_its_finetune(
    pair: tuple[Path, Path], tmp_path: Path
) -> None:
    """A run the few-shot recipe blended (`OUT/blended`) is that blend wherever a run dir is
    named (eval, serve, the Policy list); blending it again takes the share of its finetune,
    not of the blend."""
    from policy.smolvla.checkpoint import BLENDED, resolve_checkpoint

    base, tuned = pair
    run = tmp_path / "run"
    last = run / "checkpoints" / "last" / "pretrained_model"
    shutil.copytree(tuned, last)
    assert resolve_checkpoint(run) == last
    blend_checkpoints(base, run, 0.75, run / BLENDED)
    assert resolve_checkpoint(run) == run / BLENDED
    assert resolve_checkpoint(last) == last  # lerobot's own checkpoint stays reachable
    again = load_file(str(blend_checkpoints(base, run, 0.5, tmp_path / "again") / WEIGHTS))
    once = load_file(str(blend_checkpoints(base, last, 0.5, tmp_path / "once") / WEIGHTS))
    assert all(torch.equal(again[k], once[k]) for k in once)
    shutil.rmtree(last)
    with pytest.raises(CheckpointError, match="which is gone"):
        blend_checkpoints(base, run, 0.5, tmp_path / "orphan")
