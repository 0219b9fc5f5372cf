"""oneDNN prepacked bf16 linears, and SigLIP encoder layers rewritten on them.

PyTorch's bf16 `F.linear` on CPU reorders the weight into oneDNN's blocked (AMX) layout on every
call; for the expert's 50-row inputs that costs as much as the product itself. A `PackedLinear`
holds the weight reordered once (`torch.ops.mkldnn._reorder_linear_weight`, what Inductor's
freezing pass uses) and calls `torch.ops.mkldnn._linear_pointwise`, which also fuses an
activation (`"swish"`, `"gelu"`) or a binary op with a second tensor (`"add"`, `"mul"`) into the
product's epilogue. Same maths; only the bf16 rounding points move (one rounding instead of two).

`fuse_vision_layers` replaces each SigLIP encoder layer's `forward` (an instance attribute; the
class is untouched) with one built on packed weights: q/k/v in one product, SDPA, the output
projection with the residual add fused, fc1 with the tanh-GELU fused, fc2 with the residual add
fused. LayerNorms stay `F.layer_norm` with the layer's own parameters.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Final

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

_LINEAR = torch.ops.mkldnn._linear_pointwise
#: transformers' `hidden_act` -> oneDNN post-op (attr, algorithm); others run unfused.
_FUSABLE_ACT: Final = {
    "gelu_pytorch_tanh": ("gelu", "tanh"),
    "gelu": ("gelu", "none"),
    "silu": ("swish", ""),
}


@functools.cache
def packing_available() -> str | None:
    """None when oneDNN bf16 packed linears work on this CPU, else why not (one line; oneDNN
    needs AVX512-BW/VL/DQ or AVX-NE-CONVERT for them)."""
    if not torch.backends.mkldnn.is_available():
        return "oneDNN (mkldnn) is not available in this torch build"
    try:
        w = torch.ones(4, 8, dtype=torch.bfloat16)
        y = _LINEAR(torch.ones(2, 8, dtype=torch.bfloat16), pack(w, 2), None, "none", [], "")
    except (RuntimeError, AttributeError) as e:
        return f"oneDNN bf16 packed linear failed: {e}"
    if not torch.equal(y.float(), torch.full((2, 4), 8.0)):
        return "oneDNN bf16 packed linear gave a wrong result"
    return None


def pack(weight: Tensor, rows: int) -> Tensor:
    """`weight` (out, in) bf16 reordered for oneDNN, tuned for `rows` input rows (opaque)."""
    return torch.ops.mkldnn._reorder_linear_weight(weight.detach().contiguous(), rows)


def linear(x: Tensor, w: Tensor, b: Tensor | None, act: str = "none", algo: str = "") -> Tensor:
    """act(x @ w.T + b) for a packed `w`; x (..., in) -> (..., out) in bf16."""
    return _LINEAR(x.contiguous(), w, b, act, [], algo)


def linear_binary(x: Tensor, other: Tensor, w: Tensor, b: Tensor | None, op: str) -> Tensor:
    """(x @ w.T + b) `op` other, op "add" or "mul"; `other` (..., out) bf16."""
    return _LINEAR.binary(x.contiguous(), other.contiguous(), w, b, op)


class PackedLinear(nn.Module):
    """An `nn.Linear` (bf16) on a prepacked weight; casts its input to bf16.

    `weight` is the opaque packed tensor (a plain attribute, not a parameter: it has `.dtype`
    and `.shape` as lerobot reads them, but no storage); `bias` (out,) or None.
    """

    def __init__(self, module: nn.Linear, rows: int) -> None:
        super().__init__()
        self.in_features, self.out_features = module.in_features, module.out_features
        self.weight = pack(module.weight.to(torch.bfloat16), rows)
        self.bias = None if module.bias is None else module.bias.detach().to(torch.bfloat16)

    def forward(self, x: Tensor) -> Tensor:
        if x.dtype != torch.bfloat16:
            x = x.to(torch.bfloat16)
        return linear(x, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, packed bf16"


def packed_bytes(model: nn.Module) -> int:
    """Bytes held by the packed (non-parameter) weights in `model`."""
    n = 0
    for m in model.modules():
        for value in vars(m).values():
            if isinstance(value, Tensor) and value.is_mkldnn:
                n += value.numel() * value.element_size()
            elif isinstance(value, dict):
                n += sum(
                    v.numel() * v.element_size()
                    for v in value.values()
                    if isinstance(v, Tensor) and v.is_mkldnn
                )
    return n


def pack_linears(root: nn.Module, rows: Callable[[str], int], skip: set[int] = frozenset()) -> int:
    """Replace every bf16 `nn.Linear` under `root` (except ids in `skip` and `lm_head`) by a
    `PackedLinear`; `rows(name)` is the typical input row count. Returns how many."""
    n = 0
    for name, parent in list(root.named_modules()):
        for child_name, child in list(parent.named_children()):
            full = f"{name}.{child_name}" if name else child_name
            if (
                type(child) is nn.Linear
                and child.weight.dtype == torch.bfloat16
                and id(child) not in skip
                and child_name != "lm_head"
            ):
                setattr(parent, child_name, PackedLinear(child, rows(full)))
                n += 1
    return n


class Packed:
    """A packed weight and its bias, taken from one or more `nn.Linear`s (rows concatenated)."""

    def __init__(self, linears: list[nn.Linear], rows: int) -> None:
        w = torch.cat([m.weight.detach() for m in linears], 0).to(torch.bfloat16)
        self.w = pack(w, rows)
        biases = [m.bias for m in linears]
        if all(b is None for b in biases):
            self.b = None
        else:
            self.b = torch.cat(
                [
                    m.bias.detach() if m.bias is not None else m.weight.new_zeros(m.out_features)
                    for m in linears
                ]
            ).to(torch.bfloat16)


def _layer_norm(ln: nn.LayerNorm, x: Tensor) -> Tensor:
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


def _fused_siglip_forward(layer: nn.Module, rows: int) -> Callable[..., Tensor]:
    attn, mlp = layer.self_attn, layer.mlp
    qkv = Packed([attn.q_proj, attn.k_proj, attn.v_proj], rows)
    out = Packed([attn.out_proj], rows)
    fc1, fc2 = Packed([mlp.fc1], rows), Packed([mlp.fc2], rows)
    act = _FUSABLE_ACT.get(mlp.config.hidden_act)
    heads, scale = attn.num_heads, attn.scale
    ln1, ln2 = layer.layer_norm1, layer.layer_norm2

    def forward(hidden_states: Tensor, attention_mask: Tensor | None = None, **_: Any) -> Tensor:
        b, n, e = hidden_states.shape  # (B, N, E)
        x = _layer_norm(ln1, hidden_states)
        q, k, v = (
            linear(x, qkv.w, qkv.b).view(b, n, 3, heads, e // heads).permute(2, 0, 3, 1, 4)
        )  # 3 x (B, H, N, D)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=attention_mask, scale=scale)
        att = att.transpose(1, 2).reshape(b, n, e)  # (B, N, E)
        h = linear_binary(att, hidden_states, out.w, out.b, "add")  # residual fused
        x = _layer_norm(ln2, h)
        if act is None:
            x = mlp.activation_fn(linear(x, fc1.w, fc1.b))
        else:
            x = linear(x, fc1.w, fc1.b, *act)
        return linear_binary(x, h, fc2.w, fc2.b, "add")  # (B, N, E), residual fused

    return forward


def fuse_vision_layers(vision: nn.Module, rows: int) -> set[int]:
    """Give each SigLIP encoder layer of `vision` a fused forward on packed weights.

    `rows`: typical tokens per call (cameras x patches). Returns the ids of the `nn.Linear`s it
    consumed (no longer called; `pack_linears` can skip them).
    """
    used: set[int] = set()
    for layer in vision.encoder.layers:
        if layer.self_attn.is_causal or layer.training:
            raise RuntimeError("fused SigLIP layers are for eval, non-causal attention only")
        layer.forward = _fused_siglip_forward(layer, rows)
        a, m = layer.self_attn, layer.mlp
        used |= {id(x) for x in (a.q_proj, a.k_proj, a.v_proj, a.out_proj, m.fc1, m.fc2)}
    return used
