"""The action expert's denoise step with everything fixed per chunk computed once per chunk.

lerobot's `VLAFlowMatching.denoise_step` runs the whole `SmolVLMWithExpertModel.forward` for
each of the `num_steps` Euler steps. Within one chunk the prefix is fixed, so `ExpertStep`
(installed as the fast copy's `model.denoise_step`, same signature) computes once per chunk:

- each cross-attention layer's expert K/V: `k_proj` / `v_proj` of the prefix K/V that the KV
  fill cached (lerobot projects the prefix again on every step);
- each self-attention layer's key/value buffer (B, KV, P + L, D) with the prefix part filled
  (lerobot concatenates into the `DynamicCache` and crops it back on every step);
- the attention biases and the rotary cos/sin of the suffix positions.

Per step it runs lerobot's own `embed_suffix`, then the expert layers in the same order and
maths as `SmolVLMWithExpertModel.forward` / `forward_attn_layer` / `forward_cross_attn_layer`
(RMSNorm, rope, SDPA, o_proj + residual, RMSNorm, SiLU-gated MLP + residual), on oneDNN packed
weights with the residual adds, the SiLU and the gate product fused into the products, then the
expert's final norm and lerobot's fp32 `action_out_proj`. Shapes: B batch, L = chunk_size
suffix tokens, P prefix tokens, H heads, KV key/value heads, D head dim.
"""

from __future__ import annotations

import weakref
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
from torch import Tensor, nn

from policy.smolvla.fast.packed import Packed, linear, linear_binary

_MASK_NEG = -1e30  # additive mask; not finfo.min, so score + mask stays finite in bf16
_ROPE_WAVELENGTH = 10_000  # lerobot's apply_rope default


class _Layer(NamedTuple):
    index: int  # VLM layer index (the prefix cache's layer)
    cross: bool  # cross-attends to the projected prefix K/V (else self-attends to prefix+suffix)
    module: nn.Module  # the expert decoder layer
    qkv: Packed  # self: q, k, v stacked; cross: q only
    o: Packed
    gate: Packed
    up: Packed
    down: Packed


class _Chunk(NamedTuple):
    """Per-chunk constants, valid for one KV cache and prefix mask."""

    cache: weakref.ref  # the DynamicCache they were built from
    pad_masks: Tensor  # (B, P) the prefix pad mask they were built from
    keys: list[Tensor]  # per layer: self (B, KV, P + L, D) buffer; cross (B, KV, P, D)
    values: list[Tensor]
    bias_self: Tensor  # (B, 1, L, P + L) additive
    bias_cross: Tensor  # (B, 1, L, P) additive
    rope_self: tuple[Tensor, Tensor]  # cos, sin (B, L, 1, D/2) fp32
    rope_cross: tuple[Tensor, Tensor]


def _rope_tables(positions: Tensor, head_dim: int) -> tuple[Tensor, Tensor]:
    """cos, sin (B, L, 1, D/2) fp32, exactly as lerobot's `apply_rope` builds them."""
    d_half = head_dim // 2
    exponents = (2.0 / head_dim) * torch.arange(d_half, dtype=torch.float32)
    timescale = _ROPE_WAVELENGTH**exponents
    radians = positions[..., None].to(torch.float32) / timescale[None, None, :]
    radians = radians[..., None, :]
    return torch.cos(radians), torch.sin(radians)


def _rope(x: Tensor, table: tuple[Tensor, Tensor]) -> Tensor:
    """lerobot's `apply_rope` on x (B, L, H, D) with precomputed cos/sin; fp32 inside."""
    cos, sin = table
    x1, x2 = x.float().chunk(2, dim=-1)
    return torch.cat((x1 * cos - x2 * sin, x2 * cos + x1 * sin), dim=-1).to(x.dtype)


def _rms(norm: nn.Module, x: Tensor) -> Tensor:
    """transformers' LlamaRMSNorm (fp32 normalisation, weight in the input dtype) as one fused
    op: on bf16 the kernel normalises in fp32 too; the full-size chunk's rel. error against
    stock was the same as with the four-op form (0.253%), with one op instead of four."""
    return F.rms_norm(x, (x.shape[-1],), norm.weight, norm.variance_epsilon)


def _bias(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """bool (B, L, S) -> additive (B, 1, L, S)."""
    return torch.zeros(mask.shape, dtype=dtype).masked_fill_(~mask, _MASK_NEG)[:, None]


class ExpertStep:
    """`denoise_step(prefix_pad_masks, past_key_values, x_t, timestep) -> v_t` (B, L, A) fp32
    for the `VLAFlowMatching` `model` (a bf16 fast copy). Falls back to `stock_step` (lerobot's
    bound method) when there is no KV cache."""

    def __init__(self, model: nn.Module, stock_step: Any, rows: int) -> None:
        self.model = model
        self.stock_step = stock_step
        vwe = model.vlm_with_expert
        self.vwe = vwe
        self.heads, self.kv_heads = vwe.num_attention_heads, vwe.num_key_value_heads
        models = [vwe.get_vlm_model().text_model, vwe.lm_expert]
        _, expert_layers = vwe.get_model_layers(models)
        n_every = vwe.self_attn_every_n_layers
        self.layers: list[_Layer] = []
        for i, layer in enumerate(expert_layers):
            if layer is None:
                continue  # lerobot passes the hidden state through
            cross = "cross" in vwe.attention_mode and not (n_every > 0 and i % n_every == 0)
            a, m = layer.self_attn, layer.mlp
            if m.config.hidden_act != "silu":
                raise RuntimeError(f"expert MLP act {m.config.hidden_act!r}, expected 'silu'")
            if a.q_proj.out_features != self.heads * a.head_dim:
                raise RuntimeError("expert q_proj does not match the attention head count")
            qkv = [a.q_proj] if cross else [a.q_proj, a.k_proj, a.v_proj]
            self.layers.append(
                _Layer(
                    i,
                    cross,
                    layer,
                    Packed(qkv, rows),
                    Packed([a.o_proj], rows),
                    Packed([m.gate_proj], rows),
                    Packed([m.up_proj], rows),
                    Packed([m.down_proj], rows),
                )
            )
        self.head_dim = int(self.layers[0].module.self_attn.head_dim)
        self._chunk: _Chunk | None = None

    def consumed(self) -> set[int]:
        """Ids of the `nn.Linear`s this step no longer calls (cross k/v_proj are still used)."""
        out: set[int] = set()
        for lay in self.layers:
            a, m = lay.module.self_attn, lay.module.mlp
            mods = [a.q_proj, a.o_proj, m.gate_proj, m.up_proj, m.down_proj]
            if not lay.cross:
                mods += [a.k_proj, a.v_proj]
            out |= {id(x) for x in mods}
        return out

    # ---- per chunk -------------------------------------------------------------------------
    def _prepare(
        self,
        prefix_pad_masks: Tensor,
        cache: Any,
        suffix_pad_masks: Tensor,
        suffix_att_masks: Tensor,
        dtype: torch.dtype,
    ) -> _Chunk:
        c = self._chunk
        if c is not None and c.cache() is cache and c.pad_masks is prefix_pad_masks:
            return c
        b, p = prefix_pad_masks.shape
        n = suffix_pad_masks.shape[1]
        # the masks and positions of lerobot's denoise_step, then its cross-layer slices
        prefix_2d = prefix_pad_masks[:, None, :].expand(b, n, p)
        suffix_2d = make_att_2d_masks(suffix_pad_masks, suffix_att_masks)
        full = torch.cat([prefix_2d, suffix_2d], dim=2)  # (B, L, P + L)
        offsets = torch.sum(prefix_pad_masks, dim=-1)[:, None]
        positions = offsets + torch.cumsum(suffix_pad_masks, dim=1) - 1  # (B, L)
        cross_pos = positions - torch.min(positions, dim=1, keepdim=True).values
        keys: list[Tensor] = []
        values: list[Tensor] = []
        for lay in self.layers:
            k = cache.layers[lay.index].keys.to(dtype)  # (B, KV, P, D) post-rope prefix keys
            v = cache.layers[lay.index].values.to(dtype)
            if lay.cross:
                a = lay.module.self_attn
                kp = a.k_proj(k.transpose(1, 2).reshape(b, p, -1))  # (B, P, KV * D)
                vp = a.v_proj(v.transpose(1, 2).reshape(b, p, -1))
                keys.append(kp.view(b, p, -1, a.head_dim).transpose(1, 2).contiguous())
                values.append(vp.view(b, p, -1, a.head_dim).transpose(1, 2).contiguous())
            else:
                kb = k.new_empty(b, k.shape[1], p + n, k.shape[3])  # (B, KV, P + L, D)
                vb = v.new_empty(b, v.shape[1], p + n, v.shape[3])
                kb[:, :, :p] = k
                vb[:, :, :p] = v
                keys.append(kb)
                values.append(vb)
        c = _Chunk(
            weakref.ref(cache),
            prefix_pad_masks,
            keys,
            values,
            _bias(full, dtype),
            _bias(full[:, :, :p], dtype),
            _rope_tables(positions, self.head_dim),
            _rope_tables(cross_pos, self.head_dim),
        )
        self._chunk = c
        return c

    # ---- per step --------------------------------------------------------------------------
    def __call__(
        self, prefix_pad_masks: Tensor, past_key_values: Any, x_t: Tensor, timestep: Tensor
    ) -> Tensor:
        if past_key_values is None:
            return self.stock_step(
                prefix_pad_masks=prefix_pad_masks,
                past_key_values=past_key_values,
                x_t=x_t,
                timestep=timestep,
            )
        model = self.model
        h, suffix_pad, suffix_att = model.embed_suffix(x_t, timestep)  # h (B, L, E)
        h = h.to(torch.bfloat16)
        c = self._prepare(prefix_pad_masks, past_key_values, suffix_pad, suffix_att, h.dtype)
        b, n, _ = h.shape
        p = prefix_pad_masks.shape[1]
        hd, nh, nkv = self.head_dim, self.heads, self.kv_heads
        scale = hd**-0.5
        for j, lay in enumerate(self.layers):
            layer = lay.module
            x = _rms(layer.input_layernorm, h)
            if lay.cross:
                q = linear(x, lay.qkv.w, lay.qkv.b).view(b, n, nh, hd)
                q = _rope(q, c.rope_cross).transpose(1, 2)  # (B, H, L, D)
                k, v, bias = c.keys[j], c.values[j], c.bias_cross
            else:
                qkv = linear(x, lay.qkv.w, lay.qkv.b)  # (B, L, (H + 2 KV) D)
                q, k_new, v_new = qkv.split([nh * hd, nkv * hd, nkv * hd], dim=-1)
                q = _rope(q.view(b, n, nh, hd), c.rope_self).transpose(1, 2)
                k_new = _rope(k_new.view(b, n, nkv, hd), c.rope_self)
                k, v, bias = c.keys[j], c.values[j], c.bias_self
                k[:, :, p:] = k_new.transpose(1, 2)
                v[:, :, p:] = v_new.view(b, n, nkv, hd).transpose(1, 2)
            att = F.scaled_dot_product_attention(
                q, k, v, attn_mask=bias, scale=scale, enable_gqa=nh != k.shape[1]
            )  # (B, H, L, D)
            att = att.transpose(1, 2).reshape(b, n, nh * hd)
            h = linear_binary(att, h, lay.o.w, lay.o.b, "add")  # o_proj + residual
            x = _rms(layer.post_attention_layernorm, h)
            g = linear(x, lay.gate.w, lay.gate.b, "swish")  # silu(gate(x))
            g = linear_binary(x, g, lay.up.w, lay.up.b, "mul")  # * up(x)
            h = linear_binary(g, h, lay.down.w, lay.down.b, "add")  # down + residual
        out = _rms(self.vwe.lm_expert.norm, h)[:, -model.config.chunk_size :]
        return model.action_out_proj(out.to(torch.float32))  # (B, L, A) fp32


def use_expert_cache(policy: nn.Module, rows: int) -> ExpertStep:
    """Install an `ExpertStep` as `policy.model.denoise_step` (instance attribute)."""
    model = policy.model
    step = ExpertStep(model, model.denoise_step, rows)
    model.denoise_step = step
    return step
