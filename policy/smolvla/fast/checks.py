"""What the fast path's adapters expect of lerobot's (and transformers') internals.

Every adapter names, in `EXPECTED`, the attributes, types, signatures and source snippets it
relies on; `check_internals` reports each one that no longer holds, so the fast path falls back
to stock loudly instead of computing something else quietly.
"""

from __future__ import annotations

import inspect
from typing import Any, Final, NamedTuple

import lerobot
from lerobot.policies.smolvla import SmolVLAPolicy
from torch import nn

PINNED_LEROBOT: Final = "0.6.1"  # the lerobot version in requirements.lock


class Expect(NamedTuple):
    """One expectation on an attribute reached from the `SmolVLAPolicy` by `path`."""

    path: str  # dotted attribute path, e.g. "model.action_out_proj"
    kind: type | None = None  # isinstance check
    params: tuple[str, ...] | None = None  # leading parameter names of a callable, in order
    source: tuple[str, ...] = ()  # snippets the callable's source must contain


VWE: Final = "model.vlm_with_expert"
VISION: Final = f"{VWE}.vlm.model.vision_model"
_LAYER0: Final = f"{VISION}.encoder.layers.0"
_EXPERT0: Final = f"{VWE}.lm_expert.layers.0"

EXPECTED: dict[str, tuple[Expect, ...]] = {
    "bf16": (
        Expect("model.action_out_proj", nn.Linear),
        Expect(
            "model.denoise_step",
            params=("prefix_pad_masks", "past_key_values", "x_t", "timestep"),
            source=("suffix_out.to(dtype=torch.float32)", "self.action_out_proj(suffix_out)"),
        ),
        Expect(f"{VWE}.embed_image", source=("vision_model.dtype",)),
    ),
    "patch_matmul": (Expect(f"{VISION}.embeddings.patch_embedding", nn.Conv2d),),
    "sdpa": (
        Expect(f"{VWE}.get_attention_interface", params=()),
        Expect(
            f"{VWE}.eager_attention_forward",
            params=(
                "attention_mask",
                "batch_size",
                "head_dim",
                "query_states",
                "key_states",
                "value_states",
            ),
        ),
        Expect(f"{VWE}.forward_attn_layer", source=("self.get_attention_interface()",)),
        Expect(f"{VWE}.forward_cross_attn_layer", source=("self.get_attention_interface()",)),
        Expect(f"{VWE}.num_attention_heads", int),
        Expect(f"{VWE}.num_key_value_heads", int),
    ),
    "vision_batch": (
        Expect(
            "model.embed_prefix",
            params=("images", "img_masks", "lang_tokens", "lang_masks", "state"),
            source=("self.vlm_with_expert.embed_image(img)",),
        ),
        Expect("model.sample_actions", source=("self.embed_prefix(",)),
        Expect(f"{VWE}.embed_image", params=("image",)),
    ),
    "packed_linear": (Expect("model.action_out_proj", nn.Linear),),
    "fused_vision": (
        Expect(f"{VISION}.encoder.layers", nn.ModuleList),
        Expect(
            f"{_LAYER0}.forward",
            params=("hidden_states", "attention_mask"),
            source=(
                "self.layer_norm1(hidden_states)",
                "hidden_states = residual + hidden_states",
                "self.layer_norm2(hidden_states)",
                "self.mlp(hidden_states)",
            ),
        ),
        Expect(f"{_LAYER0}.layer_norm1", nn.LayerNorm),
        Expect(f"{_LAYER0}.layer_norm2", nn.LayerNorm),
        Expect(
            f"{_LAYER0}.self_attn.forward",
            source=("self.q_proj(hidden_states)", "scaling=self.scale", "self.out_proj("),
        ),
        Expect(f"{_LAYER0}.self_attn.is_causal", bool),
        Expect(f"{_LAYER0}.self_attn.scale", float),
        Expect(f"{_LAYER0}.self_attn.num_heads", int),
        Expect(f"{_LAYER0}.mlp.forward", source=("self.fc1(", "self.activation_fn(", "self.fc2(")),
        Expect(f"{_LAYER0}.mlp.config.hidden_act", str),
    ),
    "expert_cache": (
        Expect(
            "model.denoise_step",
            params=("prefix_pad_masks", "past_key_values", "x_t", "timestep"),
            source=(
                "self.embed_suffix(x_t, timestep)",
                "make_att_2d_masks(suffix_pad_masks, suffix_att_masks)",
                "torch.cat([prefix_pad_2d_masks, suffix_att_2d_masks], dim=2)",
                "torch.cumsum(suffix_pad_masks, dim=1) - 1",
                "suffix_out[:, -self.config.chunk_size :]",
                "self.action_out_proj(suffix_out)",
            ),
        ),
        Expect("model.embed_suffix", params=("noisy_actions", "timestep")),
        Expect(
            f"{VWE}.forward",
            source=(
                "self.get_model_layers(models)",
                "layer_idx % self.self_attn_every_n_layers == 0",
                "after_first_residual = out_emb.clone()",
                "layer.post_attention_layernorm(out_emb)",
                "models[i].norm(hidden_states)",
            ),
        ),
        Expect(
            f"{VWE}.forward_attn_layer",
            source=("apply_rope(query_states, position_ids_)", "past_key_values.update("),
        ),
        Expect(
            f"{VWE}.forward_cross_attn_layer",
            source=(
                "past_key_values.layers[layer_idx].keys",
                "expert_position_id - torch.min(expert_position_id, dim=1, keepdim=True).values",
                "apply_rope(expert_query_state, expert_position_id)",
            ),
        ),
        Expect(f"{VWE}.get_model_layers", params=("models",)),
        Expect(f"{VWE}.attention_mode", str),
        Expect(f"{VWE}.self_attn_every_n_layers", int),
        Expect(f"{VWE}.num_attention_heads", int),
        Expect(f"{VWE}.num_key_value_heads", int),
        Expect(f"{VWE}.lm_expert.norm.variance_epsilon", float),
        Expect(f"{_EXPERT0}.input_layernorm.forward", source=("torch.rsqrt(variance",)),
        Expect(
            f"{_EXPERT0}.mlp.forward", source=("self.act_fn(self.gate_proj(x)) * self.up_proj(x)",)
        ),
        Expect(f"{_EXPERT0}.mlp.config.hidden_act", str),
    ),
    "small_op_threads": (
        Expect(f"{VWE}.forward", params=("attention_mask", "position_ids")),
        Expect("model.denoise_step"),
    ),
    "adaptive_threads": (
        Expect(f"{VISION}.forward", params=("pixel_values",)),
        Expect(f"{VWE}.forward", params=("attention_mask", "position_ids")),
        Expect("model.denoise_step", params=("prefix_pad_masks", "past_key_values")),
        Expect("model.sample_actions", source=("past_key_values=past_key_values",)),
    ),
    "num_steps": (Expect("model.sample_actions", source=("self.config.num_steps",)),),
    "image_pad": (Expect("prepare_images", source=("self.config.resize_imgs_with_padding",)),),
    "copy": (Expect("config"), Expect("model.config")),
}


def resolve(root: Any, path: str) -> Any:
    """`root.a.b.0.c` for path "a.b.0.c" (integers index sequences)."""
    obj = root
    for part in path.split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
    return obj


def check(root: Any, exp: Expect) -> str | None:
    """None when `exp` holds on `root`, else what differs (one line)."""
    try:
        obj = resolve(root, exp.path)
    except (AttributeError, IndexError, TypeError) as e:
        return f"{exp.path}: missing ({e})"
    if exp.kind is not None and not isinstance(obj, exp.kind):
        return f"{exp.path}: is {type(obj).__name__}, expected {exp.kind.__name__}"
    if exp.params is not None:
        try:
            names = tuple(inspect.signature(obj).parameters)
        except (TypeError, ValueError) as e:
            return f"{exp.path}: no signature ({e})"
        if names[: len(exp.params)] != exp.params or (not exp.params and names):
            return f"{exp.path}: signature {names}, expected {exp.params}"
    if exp.source:
        try:
            src = inspect.getsource(obj)
        except (TypeError, OSError) as e:
            return f"{exp.path}: source unavailable ({e})"
        lost = [s for s in exp.source if s not in src]
        if lost:
            return f"{exp.path}: source no longer contains {lost}"
    return None


def patch_conv_problem(conv: nn.Conv2d) -> str | None:
    """Why `conv` is not a kernel=stride patchifier (None if it is)."""
    p = conv.kernel_size
    ok = (
        conv.stride == p
        and conv.groups == 1
        and conv.dilation == (1, 1)
        and conv.padding in ("valid", (0, 0))
        and conv.padding_mode == "zeros"
    )
    return None if ok else f"patch_embedding is not a kernel=stride patchifier: {conv}"


def check_internals(policy: SmolVLAPolicy, adapters: list[str]) -> list[str]:
    """What the named adapters find changed in `policy`'s internals ([] = all as expected)."""
    problems = []
    for name in adapters:
        for exp in EXPECTED[name]:
            why = check(policy, exp)
            if why is not None:
                problems.append(f"[{name}] {why}")
    if "patch_matmul" in adapters and not any("patch_matmul" in p for p in problems):
        why = patch_conv_problem(resolve(policy, f"{VISION}.embeddings.patch_embedding"))
        if why:
            problems.append(f"[patch_matmul] {why}")
    return problems


def check_version() -> str | None:
    """A warning line when the installed lerobot is not the pinned one, else None."""
    if lerobot.__version__ != PINNED_LEROBOT:
        return (
            f"smolvla_fast was written and tested against lerobot {PINNED_LEROBOT}; "
            f"installed is {lerobot.__version__}: its internals checks decide what attaches"
        )
    return None
