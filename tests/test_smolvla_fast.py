"""The fast SmolVLA path on the tiny random model: equivalent to stock fp32, falls back loudly,
does what its preset flags say, warms up without blocking.

Relative error = ||fast - stock|| / ||stock|| (Frobenius over the chunk) on the *unnormalised*
actions (after lerobot's postprocessor), for the same weights, inputs and `noise` tensor.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from policy.features import CAMERAS, STATE, image_key
from policy.smolvla.fast import accelerate as sf
from policy.smolvla.fast.accelerate import PackedLinear
from policy.smolvla.fast.expert_step import ExpertStep
from policy.smolvla.fast.packed import fuse_vision_layers
from policy.smolvla.fast.threads import few_threads
from policy.smolvla.offline import build_smolvlm_dir, make_random_policy, make_smolvla_config
from tests.support.cpu import needs_packed_linear

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny() -> tuple[Any, Any, Any, dict[str, Any], torch.Tensor]:
    """(policy, pre, post, batch, noise) for the tiny random SmolVLA, two 256 px cameras."""
    config = make_smolvla_config(build_smolvlm_dir("tiny"), "tiny")
    policy, pre, post = make_random_policy(config, seed=0)
    rng = np.random.default_rng(0)
    obs: dict[str, Any] = {STATE: torch.tensor([0.0, -20.0, 30.0, 10.0, 0.0, 40.0]), "task": "x"}
    obs["task"] = "pick up the red cube"
    for cam in CAMERAS:
        obs[image_key(cam)] = torch.from_numpy(rng.random((3, 256, 256), dtype=np.float32))
    with torch.inference_mode():
        batch = pre(obs)
    noise = torch.randn(1, config.chunk_size, config.max_action_dim, generator=torch.Generator())
    return policy, pre, post, batch, noise


def _actions(post: Any, chunk: torch.Tensor) -> torch.Tensor:
    """Unnormalised (chunk, 6) actions [SO-100 units]."""
    with torch.inference_mode():
        return post(chunk.clone())[0].float()


def _run(handle_or_policy: Any, batch: dict[str, Any], noise: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return handle_or_policy.predict_action_chunk(dict(batch), noise=noise.clone())


def test_pinned_version_matches_the_lock() -> None:
    lock = (ROOT / "requirements.lock").read_text()
    assert re.search(rf"^lerobot=={re.escape(sf.PINNED_LEROBOT)}$", lock, re.M)
    assert sf.check_version() is None


@pytest.mark.parametrize("preset", [pytest.param("fast", marks=needs_packed_linear), "fast-v1"])
def test_fast_matches_stock_fp32_within_1_percent(tiny: Any, preset: str) -> None:
    policy, _, post, batch, noise = tiny
    stock = _actions(post, _run(policy, batch, noise))
    with warnings.catch_warnings():
        warnings.simplefilter("error", sf.FastPathWarning)
        handle = sf.accelerate(policy, preset)
    assert handle.active and handle.fallback_reason is None
    fast = _actions(post, _run(handle, batch, noise))
    err = sf.relative_error(fast, stock)
    assert 0 < err < 0.01, f"rel. error {err:.4%}"
    # the stock policy itself is untouched: still fp32 and bit-identical
    assert next(policy.parameters()).dtype == torch.float32
    assert torch.equal(_actions(post, _run(policy, batch, noise)), stock)


@needs_packed_linear
def test_adapters_attach(tiny: Any) -> None:
    handle = sf.accelerate(tiny[0], "fast")
    fast = handle.fast
    vwe = fast.model.vlm_with_expert
    vision = vwe.vlm.model.vision_model
    assert vision.embeddings.patch_embedding.__class__ is sf.PatchLinear
    assert vwe.get_attention_interface().__name__ == "attend"
    assert fast.model.action_out_proj.weight.dtype == torch.float32
    assert type(fast.model.action_out_proj) is torch.nn.Linear  # fp32, not packed
    assert type(fast.model.state_proj) is sf.PackedLinear
    assert type(vwe.vlm.model.text_model.layers[0].self_attn.q_proj) is sf.PackedLinear
    assert all("forward" in vars(layer) for layer in vision.encoder.layers)  # fused SigLIP
    assert isinstance(fast.model.denoise_step.__wrapped__, ExpertStep)  # in a thread chooser
    assert sf.param_bytes(fast) > 0


@needs_packed_linear
def test_vision_batch_makes_one_siglip_call_for_both_cameras(tiny: Any) -> None:
    policy, _, _, batch, noise = tiny
    handle = sf.accelerate(policy, "fast")
    vision = handle.fast.model.vlm_with_expert.vlm.model.vision_model
    batches: list[int] = []
    hook = vision.register_forward_pre_hook(
        lambda m, a, kw: batches.append(kw["pixel_values"].shape[0]), with_kwargs=True
    )
    try:
        _run(handle, batch, noise)
    finally:
        hook.remove()
    assert batches == [len(CAMERAS)]
    assert "embed_image" not in vars(handle.fast.model.vlm_with_expert)  # class method again


@needs_packed_linear
def test_packed_linear_is_the_linear() -> None:
    lin = torch.nn.Linear(48, 40).to(torch.bfloat16)
    x = torch.randn(2, 7, 48)  # fp32 in: cast like the bf16 hook does
    with torch.inference_mode():
        torch.testing.assert_close(
            PackedLinear(lin, 7)(x), lin(x.bfloat16()), rtol=1.6e-2, atol=1e-2
        )


@needs_packed_linear
def test_fused_siglip_layer_is_the_layer(tiny: Any) -> None:
    fast = sf.accelerate(tiny[0], "fast-v1").fast  # bf16, unfused
    layer = fast.model.vlm_with_expert.vlm.model.vision_model.encoder.layers[0]
    x = torch.randn(2, 16, layer.embed_dim, dtype=torch.bfloat16)
    with torch.inference_mode():
        ref = layer(x, None).float()
        fuse_vision_layers(fast.model.vlm_with_expert.vlm.model.vision_model, 32)
        out = layer(x, None).float()
    assert "forward" in vars(layer)
    assert sf.relative_error(out, ref) < 0.01


@needs_packed_linear
def test_expert_step_projects_the_prefix_once_per_chunk(tiny: Any) -> None:
    """Cross-attention layers project the prefix K/V once per chunk (lerobot: every step)."""
    policy, _, post, batch, noise = tiny
    handle = sf.accelerate(policy, "fast")
    step = handle.fast.model.denoise_step.__wrapped__
    cross = [lay for lay in step.layers if lay.cross]
    assert cross and any(not lay.cross for lay in step.layers)
    calls: list[int] = []
    k_proj = cross[0].module.self_attn.k_proj
    hook = k_proj.register_forward_pre_hook(lambda m, a: calls.append(a[0].shape[1]))
    try:
        first = _run(handle, batch, noise)
        assert len(calls) == 1  # one chunk, num_steps (4) steps
        second = _run(handle, batch, noise)
    finally:
        hook.remove()
    assert len(calls) == 2  # a new chunk (new KV cache) is projected again
    assert torch.equal(first, second)
    # and the step agrees with lerobot's own denoise step on the same bf16 copy
    del handle.fast.model.denoise_step  # back to lerobot's VLAFlowMatching.denoise_step
    lerobot_bf16 = _actions(post, _run(handle, batch, noise))
    assert sf.relative_error(_actions(post, first), lerobot_bf16) < 0.01


def test_patch_linear_is_the_conv(tiny: Any) -> None:
    conv = tiny[0].model.vlm_with_expert.vlm.model.vision_model.embeddings.patch_embedding
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        torch.testing.assert_close(sf.PatchLinear(conv)(x), conv(x), rtol=1e-5, atol=1e-5)


def test_sdpa_matches_eager_with_padded_rows(tiny: Any) -> None:
    vwe = tiny[0].model.vlm_with_expert
    h, kv, d = vwe.num_attention_heads, vwe.num_key_value_heads, 16
    q, k, v = torch.randn(1, 5, h, d), torch.randn(1, 7, kv, d), torch.randn(1, 7, kv, d)
    mask = torch.ones(1, 5, 7, dtype=torch.bool)
    mask[:, :, 5:] = False
    mask[:, 4] = False  # a fully masked (padding) row: uniform in eager, must not be NaN
    ref = vwe.eager_attention_forward(mask, 1, d, q, k, v)
    out = sf.make_sdpa_attention(h, kv)(mask, 1, d, q, k, v)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


def test_changed_internals_fall_back_to_stock_loudly(tiny: Any, monkeypatch: Any) -> None:
    policy, _, post, batch, noise = tiny
    stock = _actions(post, _run(policy, batch, noise))
    changed = (*sf.EXPECTED["sdpa"], sf.Expect("model.vlm_with_expert.fused_qkv_proj"))
    monkeypatch.setitem(sf.EXPECTED, "sdpa", changed)
    with pytest.warns(sf.FastPathWarning, match="fused_qkv_proj: missing"):
        handle = sf.accelerate(policy, "fast")
    assert not handle.active and handle.fast is None
    assert "fused_qkv_proj" in handle.fallback_reason
    assert torch.equal(_actions(post, _run(handle, batch, noise)), stock)


def test_a_policy_with_a_changed_signature_falls_back(tiny: Any) -> None:
    policy, _, post, batch, noise = tiny
    stock = _actions(post, _run(policy, batch, noise))
    vwe = policy.model.vlm_with_expert
    original = vwe.eager_attention_forward
    vwe.eager_attention_forward = lambda *args: original(*args)  # a "new lerobot" signature
    try:
        with pytest.warns(sf.FastPathWarning, match="eager_attention_forward: signature"):
            handle = sf.accelerate(policy, "fast")
        assert not handle.active
        assert torch.equal(_actions(post, _run(handle, batch, noise)), stock)
    finally:
        del vwe.eager_attention_forward


def test_a_policy_missing_an_attribute_falls_back(tiny: Any) -> None:
    policy = tiny[0]
    with pytest.warns(sf.FastPathWarning, match="action_out_proj: missing"):
        handle = sf.accelerate(policy.model, "fast")  # not a SmolVLAPolicy: no .model. path
    assert not handle.active and handle.fast is None


@needs_packed_linear
@pytest.mark.parametrize(("preset", "steps", "pad"), [("fast-3steps", 3, 64), ("fast-256", 4, 256)])
def test_preset_flags_do_what_they_say(tiny: Any, preset: str, steps: int, pad: int) -> None:
    policy, _, _, batch, noise = tiny
    handle = sf.accelerate(policy, preset)
    fast = handle.fast
    assert fast.config.num_steps == steps and policy.config.num_steps == 4
    assert tuple(fast.config.resize_imgs_with_padding) == (pad, pad)
    assert tuple(policy.config.resize_imgs_with_padding) == (64, 64)
    calls: list[int] = []
    sizes: list[tuple[int, int]] = []  # (images in the call, side [px])
    model = fast.model
    step = model.denoise_step
    model.denoise_step = lambda **kw: (calls.append(1), step(**kw))[1]
    vision = model.vlm_with_expert.vlm.model.vision_model
    hook = vision.register_forward_pre_hook(
        lambda m, a, kw: sizes.append(tuple(kw["pixel_values"].shape[::3])), with_kwargs=True
    )
    try:
        _run(handle, batch, noise)
    finally:
        hook.remove()
        del model.denoise_step
    assert len(calls) == steps
    assert sizes == [(len(CAMERAS), pad)]  # both cameras in one batched call


def test_stock_preset_is_stock(tiny: Any) -> None:
    policy, _, post, batch, noise = tiny
    handle = sf.accelerate(policy, "stock")
    assert not handle.active and handle.fallback_reason is None
    assert torch.equal(_run(handle, batch, noise), _run(policy, batch, noise))


def test_unknown_preset_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="fast-5steps"):
        sf.get_preset("fastest")
    with pytest.raises(ValueError, match="multiple of 64"):
        sf.FastPreset("bad", image_pad=300)
    with pytest.raises(ValueError, match="need bf16 and packed_linear"):
        sf.FastPreset("bad", bf16=True, expert_cache=True)


def test_presets_describe_themselves() -> None:
    assert sf.PRESETS["fast"].equivalent and not sf.PRESETS["fast-5steps"].equivalent
    assert "per-chunk expert cache" in sf.PRESETS["fast"].summary
    assert "5 flow steps" in sf.PRESETS["fast-5steps"].summary
    assert sf.PRESETS["stock"].summary == "stock"


@needs_packed_linear
def test_few_threads_restores_the_process_setting(tiny: Any) -> None:
    before = torch.get_num_threads()
    with few_threads(1):
        with few_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    policy, _, _, batch, noise = tiny
    handle = sf.accelerate(policy, "fast-1thread")
    seen: list[int] = []
    hook = handle.fast.model.action_out_proj.register_forward_pre_hook(
        lambda m, a: seen.append(torch.get_num_threads())
    )
    try:
        _run(handle, batch, noise)
    finally:
        hook.remove()
    assert set(seen) == {1} and torch.get_num_threads() == before


@needs_packed_linear
def test_adaptive_threads_run_each_phase_on_its_chosen_count(tiny: Any) -> None:
    policy, _, _, batch, noise = tiny
    before = torch.get_num_threads()
    handle = sf.accelerate(policy, "fast")
    choosers = handle.thread_choosers
    assert [c.name for c in choosers] == ["vision", "KV fill", "denoise step"]
    seen: list[tuple[int, int]] = []  # (threads in the denoise step, the chooser's pick)
    denoise = choosers[2]
    hook = handle.fast.model.action_out_proj.register_forward_pre_hook(
        lambda m, a: seen.append((torch.get_num_threads(), denoise.pick()))
    )
    try:
        for _ in range(3):
            _run(handle, batch, noise)
    finally:
        hook.remove()
    assert torch.get_num_threads() == before
    steps = handle.fast.config.num_steps
    assert sum(denoise.calls.values()) == 3 * steps - 3  # a chunk's first step is not a sample
    assert all(denoise.calls[n] > 0 for n in denoise.candidates)  # it tried each count
    assert [c.follow for c in choosers] == [denoise, denoise, None]
    assert all(sum(c.calls.values()) == 3 for c in choosers[:2])  # once per chunk
    assert len(seen) == 3 * steps and all(t == pick for t, pick in seen)
