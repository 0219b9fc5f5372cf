"""The SmolVLA backend: a tiny offline checkpoint predicts SO-100 chunks; checkpoints that do not
fit the scene, or are malformed, are refused with a message naming the problem; on CPU it serves
stock at once and switches to the fast path once that is warm, or says why it stays stock."""

from __future__ import annotations

import json
import logging
import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.smolvla.backend import SmolVLABackend, load_policy_spec
from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch, resolve_checkpoint
from policy.smolvla.fast import accelerate as sf
from policy.smolvla.offline import build_random_pretrained
from policy.types import Observation
from scenes.so100 import so100_limits
from tests.support.cpu import needs_packed_linear
from tests.test_train_offline import synthetic_images


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def tiny_ckpt(cache: Path) -> Path:
    return build_random_pretrained(cache / "pm", "tiny", cache_dir=cache)


def _obs(t: int = 0) -> Observation:
    state = np.array([0.0, 10.0, -20.0, 5.0, 0.0, 30.0])  # SO-100 units
    return Observation(t, state, "put the red cube in the bin", synthetic_images(t))


def _edited(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    cfg = json.loads((dst / "config.json").read_text())
    edit(cfg)
    (dst / "config.json").write_text(json.dumps(cfg))
    return dst


def test_tiny_predicts_a_chunk_in_so100_units(tiny_ckpt: Path) -> None:
    policy = SmolVLABackend.load(tiny_ckpt)
    assert policy.cameras == ("top", "wrist") and not policy.needs_cubes
    assert policy.camera_keys == {
        "top": "observation.images.top",
        "wrist": "observation.images.wrist",
    }
    chunk = policy.infer(_obs(7))
    lim = so100_limits()
    assert chunk.actions.shape == (policy.chunk_size, 6) == (50, 6)
    assert chunk.start_timestep == 7 and chunk.instruction == "put the red cube in the bin"
    assert np.all(chunk.actions >= lim[:, 0]) and np.all(chunk.actions <= lim[:, 1])
    assert np.ptp(chunk.actions, axis=0).max() > 0  # a real, varying prediction
    assert {"vision", "total"} <= set(chunk.timings)
    assert 0 < chunk.timings["vision"] < chunk.timings["total"]
    policy.reset()


def test_load_policy_spec_tiny_and_scripted(cache: Path) -> None:
    from scenes.env import TabletopEnv

    model = TabletopEnv().model
    tiny = load_policy_spec("tiny", model, cache_dir=cache)
    assert tiny.name == "tiny" and tiny.chunk_size == 50
    assert load_policy_spec("scripted", model).needs_cubes


def test_smolvla_base_camera_keys_are_mapped(cache: Path, tmp_path: Path) -> None:
    ckpt = build_random_pretrained(
        tmp_path / "base", "tiny", cache_dir=cache, cameras=("camera1", "camera2")
    )
    policy = SmolVLABackend.load(ckpt)
    assert policy.camera_keys == {
        "top": "observation.images.camera1",
        "wrist": "observation.images.camera2",
    }
    assert policy.infer(_obs()).actions.shape == (50, 6)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["input_features"]["observation.state"].update(shape=[7]), "state dim"),
        (lambda c: c["output_features"]["action"].update(shape=[14]), "action dim"),
        (lambda c: c["input_features"].pop("observation.state"), "no 'observation.state'"),
        (
            lambda c: c.update(
                input_features={
                    "observation.state": {"type": "STATE", "shape": [6]},
                    "observation.images.side": {"type": "VISUAL", "shape": [3, 256, 256]},
                }
            ),
            "no scene camera",
        ),
        (lambda c: c.update(type="act"), "'act' policy"),
    ],
)
def test_mismatched_features_are_refused(tiny_ckpt: Path, tmp_path: Path, edit, message) -> None:
    bad = _edited(tiny_ckpt, tmp_path / "bad", edit)
    with pytest.raises(CheckpointMismatch, match=message):
        SmolVLABackend.load(bad)


def test_stats_keyed_for_other_features_are_refused(cache: Path, tmp_path: Path) -> None:
    """lerobot#1763: stats for someone else's features would skip normalization silently."""
    other = {
        "observation.joints": {"mean": np.zeros(6, np.float32), "std": np.ones(6, np.float32)},
        "actions": {"mean": np.zeros(6, np.float32), "std": np.ones(6, np.float32)},
    }
    ckpt = build_random_pretrained(tmp_path / "o", "tiny", dataset_stats=other, cache_dir=cache)
    with pytest.raises(CheckpointMismatch, match="no normalization stats for 'observation.state'"):
        SmolVLABackend.load(ckpt)


def test_malformed_checkpoints_are_refused(tiny_ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        SmolVLABackend.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no config.json"):
        SmolVLABackend.load(tmp_path / "empty")
    no_weights = tmp_path / "no_weights"
    shutil.copytree(tiny_ckpt, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing model.safetensors"):
        SmolVLABackend.load(no_weights)
    bad_json = tmp_path / "bad_json"
    shutil.copytree(tiny_ckpt, bad_json)
    (bad_json / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        SmolVLABackend.load(bad_json)
    no_proc = tmp_path / "no_proc"
    shutil.copytree(tiny_ckpt, no_proc)
    (no_proc / "policy_preprocessor.json").unlink()
    with pytest.raises(CheckpointError, match="lacks policy_preprocessor.json"):
        SmolVLABackend.load(no_proc)


def test_run_dir_layouts_resolve(tiny_ckpt: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    pm = run / "checkpoints" / "000005" / "pretrained_model"
    shutil.copytree(tiny_ckpt, pm)
    (run / "checkpoints" / "last").symlink_to("000005")
    last = run / "checkpoints" / "last" / "pretrained_model"
    assert resolve_checkpoint(run) == last
    assert resolve_checkpoint(last) == last
    assert resolve_checkpoint(pm.parent) == pm


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@needs_packed_linear
def test_stock_serves_at_once_while_the_fast_path_warms_up(
    tiny_ckpt: Path, held_fast_path: threading.Event
) -> None:
    release = held_fast_path
    t0 = time.perf_counter()
    backend = SmolVLABackend.load(tiny_ckpt)  # fast="fast" is the default on CPU
    assert backend.speed_status() == "stock (fast path warming up: fast)"
    backend.reset()  # the noise sequence restarts
    stock = backend.infer(_obs(3))
    assert time.perf_counter() - t0 < 60  # served without waiting for the fast path
    assert stock.actions.shape == (50, 6) and stock.timings["vision"] > 0
    assert backend.speed_status().startswith("stock (fast path warming up")
    release.set()
    assert backend.fast.wait(timeout=120), backend.speed_status()
    assert backend.speed_status().startswith("fast (fast: bf16, ")
    assert backend.fast.rel_error is not None and backend.fast.rel_error < 0.01
    assert backend.fast.warm_up_s is not None and backend.fast.warm_up_s > 0
    backend.reset()  # the same noise as the stock chunk
    fast = backend.infer(_obs(3))
    assert _rel(fast.actions, stock.actions) < 0.01
    assert 0 < fast.timings["vision"] < fast.timings["total"]
    assert backend.fast.policy is not backend.policy  # the bf16 copy serves
    assert next(backend.policy.parameters()).dtype == torch.float32  # stock untouched
    backend.reset()


def test_stock_is_one_flag_away(cache: Path) -> None:
    from scenes.env import TabletopEnv

    backend = load_policy_spec("tiny", TabletopEnv().model, cache_dir=cache, fast=None)
    assert backend.speed_status() == "stock (by request)"
    assert backend.fast.start() is None and backend.fast.policy is backend.policy
    assert backend.infer(_obs()).actions.shape == (50, 6)


def test_a_cpu_without_packed_bf16_serves_stock_at_once_and_says_why(
    tiny_ckpt: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An AVX2-only CPU (no AVX512, no AVX-NE-CONVERT): no warm-up is started at all."""
    from policy.smolvla.fast import switch

    monkeypatch.setattr(switch, "packing_available", lambda: "needs avx512bw (test)")
    backend = SmolVLABackend.load(tiny_ckpt)
    assert backend.fast.done.is_set() and backend.fast.start() is None
    assert (
        backend.speed_status() == "stock (this CPU cannot run preset fast: needs avx512bw (test))"
    )
    assert backend.fast.policy is backend.policy
    assert backend.infer(_obs()).actions.shape == (50, 6)


@needs_packed_linear
def test_a_failing_fast_path_stays_stock_and_says_why(
    tiny_ckpt: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    changed = (*sf.EXPECTED["expert_cache"], sf.Expect("model.vlm_with_expert.fused_kv_cache"))
    monkeypatch.setitem(sf.EXPECTED, "expert_cache", changed)
    with caplog.at_level(logging.WARNING, logger="policy.smolvla.fast.switch"):
        backend = SmolVLABackend.load(tiny_ckpt)
        assert not backend.fast.wait(timeout=120)
    status = backend.speed_status()
    assert status.startswith("stock (fast path failed: [expert_cache]"), status
    assert "fused_kv_cache" in status
    assert any("stock serves" in r.getMessage() for r in caplog.records)
    assert backend.fast.policy is backend.policy
    assert backend.infer(_obs()).actions.shape == (50, 6)


@needs_packed_linear
def test_a_fast_path_off_stock_is_refused_in_one_short_line(
    tiny_ckpt: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With no tolerance, bf16's small error is a refusal: the Policy panel's status line says
    by how much, in one short line without the exception's name, and stock serves."""
    from policy.smolvla.fast import switch

    monkeypatch.setattr(switch, "VERIFY_TOL", 0.0)
    backend = SmolVLABackend.load(tiny_ckpt)
    assert not backend.fast.wait(timeout=120)
    status = backend.speed_status()
    assert re.fullmatch(
        r"stock \(fast path failed: \d+\.\d\d% off stock on the warm-up batch, over 0%\)", status
    ), status
    assert backend.fast.rel_error is not None and backend.fast.rel_error > 0
    assert backend.fast.policy is backend.policy
    assert backend.infer(_obs()).actions.shape == (50, 6)


def test_an_unknown_fast_preset_lists_the_valid_ones(tiny_ckpt: Path) -> None:
    with pytest.raises(ValueError, match="fast-5steps"):
        SmolVLABackend.load(tiny_ckpt, fast="fastest")


def test_an_episode_after_reset_repeats_its_chunks() -> None:
    """The flow noise restarts at every reset: episode results do not depend on what ran
    before in the process (eval is reproducible per seed)."""
    from policy.smolvla.backend import load_policy_spec
    from scenes.env import TabletopEnv

    env = TabletopEnv()
    policy = load_policy_spec("tiny", env.model, fast=None)
    obs = Observation(0, np.zeros(6), "put the red cube in the bin", synthetic_images(0))
    policy.reset()
    first = [policy.infer(obs).actions for _ in range(2)]
    policy.infer(obs)  # something else ran in between
    policy.reset()
    again = [policy.infer(obs).actions for _ in range(2)]
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert not np.array_equal(first[0], first[1])  # positive control: the noise does change
