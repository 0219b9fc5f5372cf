"""A faster CPU inference path for lerobot's `SmolVLAPolicy`, as adapters (no installed edits).

`accelerate(policy, "fast")` returns a `FastHandle`: an accelerated *copy* of the policy beside
the untouched stock policy (so stock keeps serving while `fast.switch.FastSwitch` warms and
checks the copy). The adapters (`fast.adapters`), each switched by a `FastPreset` flag
(`fast.presets`):

- `bf16`: weights in bfloat16 except `model.action_out_proj` (fp32, as the stock denoise step
  casts the expert output to fp32 before it); a forward pre-hook casts every Linear/Conv2d input
  to its weight dtype; the Euler integration stays fp32 (lerobot's own loop).
- `patch_matmul`: SigLIP's patch-embedding Conv2d (kernel = stride = patch) as reshape + a
  linear (same maths; oneDNN's bf16 conv is slow on this CPU).
- `sdpa`: `F.scaled_dot_product_attention` replaces lerobot's eager attention.
- `vision_batch`: all cameras through SigLIP in one batched call.
- `packed_linear`: every bf16 Linear on a oneDNN weight packed once (`fast.packed`),
  instead of reordering the weight on every call.
- `fused_vision`: SigLIP encoder layers on packed weights with q/k/v in one product and the
  GELU and residual adds fused into the products.
- `expert_cache`: the denoise step of `fast.expert_step`: the prefix's expert K/V, masks and
  rotary tables once per chunk instead of once per Euler step, fused expert layers.
- `adaptive_threads` (`fast.threads`): the vision tower, the KV fill and the denoise
  step each run on 1 thread or on all, whichever it measured faster lately (two threads win on
  a quiet CPU, one when something else takes a core); `small_op_threads` pins the KV fill and
  the denoise step instead.
- `num_steps`, `image_pad`: fewer Euler steps or a smaller SigLIP input [px] (not equivalent:
  see each preset's `deviation`).

Every adapter first checks that the lerobot internals it relies on look as expected
(`fast.checks.EXPECTED`). If any check fails, or building the copy raises, the handle
falls back to stock with a loud `warnings.warn` (and a log line) naming what changed.

Equivalence is measured as relative error ||fast - stock|| / ||stock|| (Frobenius norm over
the whole chunk) of the *unnormalised* actions against the stock fp32 chunk for the same
weights, inputs and `noise` tensor.

`torch.compile` was measured and dropped (slower than the packed oneDNN linears on this CPU):
see benchmarks/README.md.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, fields
from typing import Any, Final

import torch
from lerobot.policies.smolvla import SmolVLAPolicy
from torch import Tensor

from policy.smolvla.fast import adapters as ad
from policy.smolvla.fast import checks as checks
from policy.smolvla.fast import threads as threads
from policy.smolvla.fast.adapters import PatchLinear, make_sdpa_attention
from policy.smolvla.fast.checks import EXPECTED, PINNED_LEROBOT, Expect, check_version
from policy.smolvla.fast.packed import PackedLinear, packed_bytes, packing_available
from policy.smolvla.fast.presets import PRESETS, FastPreset, get_preset

log = logging.getLogger(__name__)


class FastPathWarning(UserWarning):
    """An adapter could not attach (lerobot/transformers internals changed): stock is used."""


# ---- checks and building ---------------------------------------------------------------------
_FLAGS: Final = tuple(f.name for f in fields(FastPreset) if f.type in ("bool", bool))


def _adapters(preset: FastPreset) -> list[str]:
    names = ["copy", *(f for f in _FLAGS if getattr(preset, f))]
    if preset.num_steps is not None:
        names.append("num_steps")
    if preset.image_pad is not None:
        names.append("image_pad")
    if preset.small_op_threads is not None:
        names.append("small_op_threads")
    return names


def check_internals(policy: SmolVLAPolicy, preset: FastPreset) -> list[str]:
    """What the preset's adapters find changed in `policy`'s internals ([] = all as expected)."""
    problems = checks.check_internals(policy, _adapters(preset))
    if preset.packed_linear and (why := packing_available()):
        problems.append(f"[packed_linear] {why}")
    return problems


def _build_fast(
    policy: SmolVLAPolicy, preset: FastPreset
) -> tuple[SmolVLAPolicy, tuple[threads.ThreadChooser, ...]]:
    """The accelerated copy and its thread choosers (internals already checked)."""
    fast = ad.copy_policy(policy, torch.bfloat16 if preset.bf16 else None)
    if fast.model.config is not fast.config or fast.config is policy.config:
        raise RuntimeError("the copied policy does not own one config of its own")
    if preset.num_steps is not None:
        ad.set_num_steps(fast, preset.num_steps)
    if preset.image_pad is not None:
        ad.set_image_pad(fast, preset.image_pad)
    rows = ad.vision_rows(fast, preset.image_pad) if preset.packed_linear else 0
    if preset.patch_matmul:
        ad.use_patch_matmul(fast, packed_rows=rows)
    if preset.packed_linear:
        ad.use_packed(fast, preset.fused_vision, preset.expert_cache, preset.image_pad)
    if preset.bf16:
        ad.add_cast_hooks(fast)
    if preset.sdpa:
        ad.use_sdpa(fast)
    if preset.vision_batch:
        ad.use_vision_batch(fast)
    if preset.small_op_threads is not None:
        threads.use_small_op_threads(fast, preset.small_op_threads)
    choosers = tuple(threads.use_adaptive_threads(fast)) if preset.adaptive_threads else ()
    return fast, choosers


def param_bytes(policy: torch.nn.Module) -> int:
    """Bytes of `policy`'s parameters plus its packed oneDNN weights."""
    return sum(p.numel() * p.element_size() for p in policy.parameters()) + packed_bytes(policy)


# ---- the result -----------------------------------------------------------------------------
@dataclass(frozen=True)
class FastHandle:
    """What `accelerate` built: the untouched `stock` policy and its accelerated copy `fast`
    (None when an adapter could not attach: `fallback_reason` says why). `thread_choosers`: the
    adaptive thread choosers attached to `fast` (vision, KV fill, denoise step), or () when the
    preset pins its threads. `FastSwitch` warms, checks and serves it."""

    stock: SmolVLAPolicy
    preset: FastPreset
    fast: SmolVLAPolicy | None
    fallback_reason: str | None = None
    thread_choosers: tuple[threads.ThreadChooser, ...] = ()

    @property
    def active(self) -> bool:
        """True when calls run on the fast copy."""
        return self.fast is not None

    @property
    def policy(self) -> SmolVLAPolicy:
        """The policy that serves a call: the fast copy, or stock when there is none."""
        return self.fast if self.fast is not None else self.stock

    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions, as `SmolVLAPolicy.predict_action_chunk`.

        `noise` (B, chunk_size, max_action_dim) fp32, or None to sample.
        """
        with torch.inference_mode():
            return self.policy.predict_action_chunk(dict(batch), noise=noise)

    def reset(self) -> None:
        """Forget lerobot's internal queues on both policies (per episode)."""
        self.stock.reset()
        if self.fast is not None:
            self.fast.reset()


def _fall_back(policy: SmolVLAPolicy, preset: FastPreset, reason: str) -> FastHandle:
    msg = f"smolvla fast path: preset {preset.name!r} falls back to stock lerobot: {reason}"
    warnings.warn(msg, FastPathWarning, stacklevel=3)
    log.warning(msg)
    return FastHandle(policy, preset, None, fallback_reason=reason)


def accelerate(policy: SmolVLAPolicy, preset: FastPreset | str = "fast") -> FastHandle:
    """A `FastHandle` for `policy` with `preset` (a `FastPreset` or a name in `PRESETS`).

    The stock policy is not modified. When an adapter's expectations fail, it warns
    (`FastPathWarning`) and the handle serves stock.
    Memory: the copy holds every parameter again (bf16: half the fp32 size).
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if preset.is_stock:
        return FastHandle(policy, preset, None)
    version = check_version()
    if version:
        warnings.warn(version, FastPathWarning, stacklevel=2)
        log.warning(version)
    problems = check_internals(policy, preset)
    if problems:
        return _fall_back(policy, preset, "; ".join(problems))
    try:
        fast, choosers = _build_fast(policy, preset)
    except Exception as e:  # noqa: BLE001 - reported loudly, stock keeps serving
        return _fall_back(policy, preset, f"building the fast copy failed: {e!r}")
    return FastHandle(policy, preset, fast, thread_choosers=choosers)


def relative_error(actions: Tensor, reference: Tensor) -> float:
    """||actions - reference|| / ||reference|| (Frobenius over the whole chunk), fp64."""
    a, r = actions.double(), reference.double()
    return float(torch.linalg.vector_norm(a - r) / torch.linalg.vector_norm(r))


__all__ = [
    "EXPECTED",
    "Expect",
    "PackedLinear",
    "param_bytes",
    "PINNED_LEROBOT",
    "PRESETS",
    "FastHandle",
    "FastPathWarning",
    "FastPreset",
    "PatchLinear",
    "accelerate",
    "check_internals",
    "check_version",
    "get_preset",
    "make_sdpa_attention",
    "relative_error",
]
