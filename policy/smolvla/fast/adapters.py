"""The fast path's adapters that attach to a copy of lerobot's `SmolVLAPolicy`.

Each one wraps, hooks or replaces (as an instance attribute, never in the installed source) one
piece of the copied policy; `fast.checks.EXPECTED` lists what each relies on.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.smolvla import SmolVLAPolicy
from torch import Tensor, nn

from policy.smolvla.fast.checks import VISION, VWE, resolve
from policy.smolvla.fast.expert_step import use_expert_cache
from policy.smolvla.fast.packed import fuse_vision_layers, pack, pack_linears

_MASK_NEG = -1e30  # additive mask; not finfo.min, so score + mask stays finite in bf16


def _keep_fp32(name: str) -> bool:
    return name.startswith("model.action_out_proj.")


def copy_policy(policy: SmolVLAPolicy, dtype: torch.dtype | None) -> SmolVLAPolicy:
    """A deep copy of `policy` with float parameters in `dtype` (None: unchanged).

    Parameters are cast while copying (no transient fp32 copy). Hook dicts are copied shallowly,
    so hooks registered on the stock modules (e.g. a backend's vision timer) also fire on the
    copy, and their owners are not deep-copied. lerobot's per-episode queues are not copied
    (stock may be appending to them meanwhile): the copy starts with fresh ones.
    """
    memo: dict[int, Any] = {}
    queues = getattr(policy, "_queues", None)
    if queues is not None:
        memo[id(queues)] = {}
    for name, p in policy.named_parameters():
        if dtype is not None and p.is_floating_point() and not _keep_fp32(name):
            memo[id(p)] = nn.Parameter(p.detach().to(dtype), requires_grad=False)
    for m in policy.modules():
        for attr, value in vars(m).items():
            if attr.endswith("hooks") and isinstance(value, dict):
                memo[id(value)] = type(value)(value)
    fast = copy.deepcopy(policy, memo)
    fast.eval()
    if queues is not None:
        fast.reset()
    return fast


def _cast_input_hook(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
    """Forward pre-hook: cast a Linear/Conv2d input to the module's weight dtype."""
    x = args[0]
    if isinstance(x, Tensor) and x.dtype != module.weight.dtype:
        return (x.to(module.weight.dtype), *args[1:])
    return None


def add_cast_hooks(policy: nn.Module) -> int:
    """Register `_cast_input_hook` on every Linear/Conv2d; returns how many."""
    n = 0
    for m in policy.modules():
        if isinstance(m, nn.Linear | nn.Conv2d):
            m.register_forward_pre_hook(_cast_input_hook)
            n += 1
    return n


class PatchLinear(nn.Module):
    """A kernel=stride Conv2d as reshape + a linear, returning the conv's (B, E, H/p, W/p)
    as a strided view, so `flatten(2).transpose(1, 2)` yields (B, N, E) without a copy.
    `packed_rows` > 0 puts the weight on a oneDNN packed bf16 linear tuned for that many rows."""

    def __init__(self, conv: nn.Conv2d, packed_rows: int = 0) -> None:
        super().__init__()
        self.patch = int(conv.kernel_size[0])  # [px]
        w = conv.weight.detach().reshape(conv.out_channels, -1)  # (E, C*p*p)
        self.packed = None if packed_rows <= 0 else pack(w.to(torch.bfloat16), packed_rows)
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = None if conv.bias is None else conv.bias  # (E,)

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape  # (B, C, H, W)
        p = self.patch
        hp, wp = h // p, w // p
        x = x.reshape(b, c, hp, p, wp, p).permute(0, 2, 4, 1, 3, 5)  # (B, hp, wp, C, p, p)
        x = x.reshape(b, hp * wp, c * p * p).to(self.weight.dtype)  # (B, N, C*p*p)
        if self.packed is not None:
            bias = None if self.bias is None else self.bias.to(torch.bfloat16)
            y = torch.ops.mkldnn._linear_pointwise(x, self.packed, bias, "none", [], "")
        else:
            y = F.linear(x, self.weight, self.bias)  # (B, N, E)
        return y.view(b, hp, wp, -1).permute(0, 3, 1, 2)  # (B, E, hp, wp), strided view


def use_patch_matmul(policy: SmolVLAPolicy, packed_rows: int = 0) -> None:
    emb = resolve(policy, f"{VISION}.embeddings")
    emb.patch_embedding = PatchLinear(emb.patch_embedding, packed_rows)


def make_sdpa_attention(num_heads: int, num_kv_heads: int) -> Callable[..., Tensor]:
    """lerobot's `eager_attention_forward(mask, batch, head_dim, q, k, v)` as SDPA.

    q: (B, L, H, D), k/v: (B, S, KV, D), mask: bool (B, L, S); returns (B, L, H*D) in v's dtype.
    Masked scores get -1e30 (not -inf), so a fully masked row is uniform, as in the eager path.
    """
    gqa = num_heads != num_kv_heads

    def attend(
        attention_mask: Tensor,
        batch_size: int,
        head_dim: int,
        query_states: Tensor,
        key_states: Tensor,
        value_states: Tensor,
    ) -> Tensor:
        dtype = value_states.dtype
        q = query_states.to(dtype).transpose(1, 2)  # (B, H, L, D)
        k = key_states.to(dtype).transpose(1, 2)  # (B, KV, S, D)
        v = value_states.transpose(1, 2)  # (B, KV, S, D)
        bias = torch.zeros(attention_mask.shape, dtype=dtype, device=q.device)
        bias = bias.masked_fill_(~attention_mask, _MASK_NEG)[:, None]  # (B, 1, L, S)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=bias, scale=head_dim**-0.5, enable_gqa=gqa
        )  # (B, H, L, D)
        return out.transpose(1, 2).reshape(batch_size, -1, num_heads * head_dim)

    return attend


def use_sdpa(policy: SmolVLAPolicy) -> None:
    vwe = resolve(policy, VWE)
    attend = make_sdpa_attention(vwe.num_attention_heads, vwe.num_key_value_heads)
    vwe.get_attention_interface = lambda: attend  # instance attribute shadows the method


def use_vision_batch(policy: SmolVLAPolicy) -> None:
    """Embed all cameras in one SigLIP call, then let lerobot's `embed_prefix` assemble the
    prefix from the precomputed embeddings (it asks `embed_image` once per camera, in order)."""
    model, vwe = policy.model, policy.model.vlm_with_expert
    embed_prefix, embed_image = model.embed_prefix, vwe.embed_image

    def batched_embed_prefix(
        images: list[Tensor],
        img_masks: list[Tensor],
        lang_tokens: Tensor,
        lang_masks: Tensor,
        state: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        if len(images) < 2 or len({tuple(i.shape) for i in images}) != 1:
            return embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        b = images[0].shape[0]
        embs = list(embed_image(torch.cat(images, 0)).split(b))  # n x (B, T, D)
        vwe.embed_image = lambda image: embs.pop(0)
        try:
            return embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        finally:
            del vwe.embed_image  # back to the class method

    model.embed_prefix = batched_embed_prefix


def vision_rows(policy: SmolVLAPolicy, pad: int | None) -> int:
    """SigLIP tokens per batched call: cameras x (pad / patch)^2."""
    cfg = policy.config
    side = pad or cfg.resize_imgs_with_padding[0]
    patch = int(resolve(policy, f"{VISION}.embeddings.patch_size"))
    return max(1, len(cfg.image_features)) * (side // patch) ** 2


def use_packed(policy: SmolVLAPolicy, fused_vision: bool, expert_cache: bool, pad: int | None):
    """oneDNN packed bf16 weights for every Linear (after the fused forwards took theirs)."""
    rows_vision = vision_rows(policy, pad)
    rows_expert = int(policy.config.chunk_size)
    rows_prefix = 2 * int(policy.config.tokenizer_max_length) + rows_vision // 16
    skip: set[int] = set()
    if fused_vision:
        skip |= fuse_vision_layers(resolve(policy, VISION), rows_vision)
    if expert_cache:
        skip |= use_expert_cache(policy, rows_expert).consumed()

    def rows(name: str) -> int:
        if ".vision_model." in name:
            return rows_vision
        if ".lm_expert." in name or name.startswith("model.action_"):
            return rows_expert
        return rows_prefix

    pack_linears(policy, rows, skip)


def set_num_steps(policy: SmolVLAPolicy, num_steps: int) -> None:
    policy.config.num_steps = int(num_steps)


def set_image_pad(policy: SmolVLAPolicy, pad: int) -> None:
    policy.config.resize_imgs_with_padding = (int(pad), int(pad))
