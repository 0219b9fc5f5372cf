"""A faster CPU inference path for lerobot's `SmolVLAPolicy`, as adapters (no installed edits).

`accelerate(policy, "fast")` returns a `FastHandle` that serves
`predict_action_chunk(batch, noise=None)` from an accelerated *copy* of the policy and leaves
the stock policy untouched (so stock keeps serving while the copy warms up, and `restore()` is
exact). The adapters (`fast.adapters`), each switched by a `FastPreset` flag:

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

`torch.compile` was measured and dropped (benchmarks/results/smolvla_fast_latency_compile.json;
full size, 4 interleaved rounds each, 1-minute load 2.1-2.4). The packed oneDNN ops cannot be
compiled (Dynamo: `mkldnn._linear_pointwise.binary` has no fake-tensor kernel), so Inductor ran
on plain bf16 weights. The old `fast-compile` preset (fast-v1 + batched cameras, compiled SigLIP
encoder and lerobot denoise step) took 257 s to warm up and ran 2.18 s against `fast`'s 1.90 s
(stock 5.27 s; 0.27% rel. error). `fast` with the SigLIP encoder and the `ExpertStep` expert
layers compiled on plain weights instead of packed ones took 77 s (SigLIP graph from the cache)
and ran 2.07 s against 1.56 s (stock 4.89 s; vision 1.16 vs 0.79 s, denoise 0.76 vs 0.61 s;
0.26%); with Inductor's `freezing` 2.21 s. Every compiled variant was 15-42% slower than `fast`:
the products dominate, and Inductor's bf16 linears on this CPU are slower than the prepacked
ones with their fused epilogues.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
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

log = logging.getLogger(__name__)


class FastPathWarning(UserWarning):
    """An adapter could not attach (lerobot/transformers internals changed): stock is used."""


# ---- presets ---------------------------------------------------------------------------------
#: flag -> how `FastPreset.summary` names it
_WORDS: Final = {
    "bf16": "bf16",
    "patch_matmul": "patch matmul",
    "sdpa": "SDPA",
    "vision_batch": "batched cameras",
    "packed_linear": "packed oneDNN linears",
    "fused_vision": "fused SigLIP",
    "expert_cache": "per-chunk expert cache",
    "adaptive_threads": "adaptive threads",
}


@dataclass(frozen=True)
class FastPreset:
    """What the fast path changes. `num_steps` / `image_pad` [px] of None keep the config's."""

    name: str
    bf16: bool = False
    patch_matmul: bool = False
    sdpa: bool = False
    vision_batch: bool = False
    packed_linear: bool = False
    fused_vision: bool = False
    expert_cache: bool = False
    num_steps: int | None = None  # Euler flow steps (stock 10)
    image_pad: int | None = None  # square SigLIP input [px] (stock 512)
    small_op_threads: int | None = None  # intra-op threads of the KV fill + denoise (None: all)
    adaptive_threads: bool = False  # 1 or all threads per phase, whichever measures faster
    deviation: str = "exact (stock)"  # measured rel. error vs stock fp32, full size

    def __post_init__(self) -> None:
        if self.num_steps is not None and self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if self.image_pad is not None and (self.image_pad <= 0 or self.image_pad % 64):
            raise ValueError(
                f"image_pad must be a positive multiple of 64 [px] (patch 16 x pixel-shuffle 4), "
                f"got {self.image_pad}; e.g. 512, 384, 256"
            )
        if (self.fused_vision or self.expert_cache) and not (self.packed_linear and self.bf16):
            raise ValueError("fused_vision / expert_cache need bf16 and packed_linear")
        if self.small_op_threads is not None and self.small_op_threads < 1:
            raise ValueError(f"small_op_threads must be >= 1, got {self.small_op_threads}")
        if self.adaptive_threads and (self.small_op_threads is not None or not self.expert_cache):
            raise ValueError("adaptive_threads needs expert_cache and no small_op_threads")
        if self.packed_linear and not self.bf16:
            raise ValueError("packed_linear needs bf16")

    @property
    def is_stock(self) -> bool:
        """True when nothing is changed (the handle just calls the stock policy)."""
        return self == FastPreset(self.name, deviation=self.deviation)

    @property
    def equivalent(self) -> bool:
        """True when only the numerics change (same steps and image size as the config)."""
        return self.num_steps is None and self.image_pad is None

    @property
    def summary(self) -> str:
        """The changes in a few words, e.g. "bf16, SDPA, 5 steps"."""
        words = [w for f, w in _WORDS.items() if getattr(self, f)]
        if self.num_steps is not None:
            words.append(f"{self.num_steps} flow steps")
        if self.image_pad is not None:
            words.append(f"{self.image_pad} px images")
        if self.small_op_threads is not None:
            words.append(f"{self.small_op_threads}-thread expert")
        return ", ".join(words) or "stock"


_V1: Final = FastPreset("fast-v1", bf16=True, patch_matmul=True, sdpa=True)
_FAST: Final = replace(
    _V1,
    name="fast",
    vision_batch=True,
    packed_linear=True,
    fused_vision=True,
    expert_cache=True,
    adaptive_threads=True,
)
#: Presets by name; `deviation` is the full-size figure from benchmarks/smolvla_fast_latency.py.
PRESETS: Final[dict[str, FastPreset]] = {
    "stock": FastPreset("stock"),
    "fast": replace(_FAST, deviation="0.26% rel. error (equivalent, <= 1%)"),
    "fast-v1": replace(_V1, deviation="0.27% rel. error (equivalent, <= 1%)"),
    "fast-1thread": replace(
        _FAST,
        name="fast-1thread",
        adaptive_threads=False,
        small_op_threads=1,
        deviation="0.25% rel. error (equivalent, <= 1%)",
    ),
    "fast-2threads": replace(
        _FAST,
        name="fast-2threads",
        adaptive_threads=False,
        deviation="0.23% rel. error (equivalent, <= 1%)",
    ),
    "fast-5steps": replace(
        _FAST, name="fast-5steps", num_steps=5, deviation="3.6% rel. error (random weights)"
    ),
    "fast-3steps": replace(
        _FAST,
        name="fast-3steps",
        num_steps=3,
        deviation="4.4% rel. error (random weights)",
    ),
    "fast-384": replace(
        _FAST,
        name="fast-384",
        image_pad=384,
        deviation="18% rel. error (random weights)",
    ),
    "fast-256": replace(
        _FAST, name="fast-256", image_pad=256, deviation="38% rel. error (random weights)"
    ),
}


def get_preset(name: str) -> FastPreset:
    """The preset called `name`; a wrong name lists the valid ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown fast preset {name!r}; choose one of {sorted(PRESETS)}") from None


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


def _build_fast(policy: SmolVLAPolicy, preset: FastPreset) -> SmolVLAPolicy:
    """The accelerated copy (internals already checked)."""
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
    if preset.adaptive_threads:
        fast.thread_choosers = threads.use_adaptive_threads(fast)
    return fast


def param_bytes(policy: torch.nn.Module) -> int:
    """Bytes of `policy`'s parameters plus its packed oneDNN weights."""
    return sum(p.numel() * p.element_size() for p in policy.parameters()) + packed_bytes(policy)


# ---- the handle ------------------------------------------------------------------------------
class FastHandle:
    """Serves `predict_action_chunk` from the fast copy when `active`, else from stock.

    Attributes: `preset`, `stock` (the untouched policy), `fast` (the copy, or None),
    `fallback_reason` (why the fast path could not attach, or None), `warm_up_s` [s] (the last
    warm-up's duration, or None).
    """

    def __init__(
        self,
        stock: SmolVLAPolicy,
        preset: FastPreset,
        fast: SmolVLAPolicy | None,
        fallback_reason: str | None = None,
        active: bool = False,
    ) -> None:
        self.stock = stock
        self.preset = preset
        self.fast = fast
        self.fallback_reason = fallback_reason
        self.warm_up_s: float | None = None
        self._active = active and fast is not None
        self.ready = threading.Event()  # set when the fast path is usable (or never will be)
        if self._active or fast is None:
            self.ready.set()

    @property
    def active(self) -> bool:
        """True when calls run on the fast copy."""
        return self._active

    @property
    def policy(self) -> SmolVLAPolicy:
        """The policy that serves the next call."""
        return self.fast if self._active and self.fast is not None else self.stock

    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions, as `SmolVLAPolicy.predict_action_chunk`.

        `noise` (B, chunk_size, max_action_dim) fp32, or None to sample.
        """
        with torch.inference_mode():
            return self.policy.predict_action_chunk(dict(batch), noise=noise)

    def warm_up(self, example_batch: dict[str, Any]) -> float:
        """Run the fast copy once on `example_batch` (oneDNN's first-call set-up), then
        activate it; returns the duration [s]. Raises what the fast path raised (stays stock)."""
        if self.fast is None:
            return 0.0
        t0 = time.perf_counter()
        with torch.inference_mode():
            self.fast.predict_action_chunk(dict(example_batch))
        self.warm_up_s = time.perf_counter() - t0
        self._active = True
        self.ready.set()
        return self.warm_up_s

    def restore(self) -> None:
        """Back to stock for good: drop the fast copy (frees its memory)."""
        self._active = False
        self.fast = None
        self.ready.set()

    def reset(self) -> None:
        """Forget lerobot's internal queues on both policies (per episode)."""
        self.stock.reset()
        if self.fast is not None:
            self.fast.reset()

    def __repr__(self) -> str:
        state = "active" if self._active else f"stock ({self.fallback_reason or 'not warm'})"
        return f"FastHandle({self.preset.name!r}, {state})"


def _fall_back(policy: SmolVLAPolicy, preset: FastPreset, reason: str) -> FastHandle:
    msg = f"smolvla_fast: preset {preset.name!r} falls back to stock lerobot: {reason}"
    warnings.warn(msg, FastPathWarning, stacklevel=3)
    log.warning(msg)
    return FastHandle(policy, preset, None, fallback_reason=reason)


def accelerate(policy: SmolVLAPolicy, preset: FastPreset | str = "fast") -> FastHandle:
    """A `FastHandle` for `policy` with `preset` (a `FastPreset` or a name in `PRESETS`).

    The stock policy is not modified; the handle is active at once (`FastSwitch` warms and
    checks it before it serves). When an adapter's expectations fail, it warns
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
        fast = _build_fast(policy, preset)
    except Exception as e:  # noqa: BLE001 - reported loudly, stock keeps serving
        return _fall_back(policy, preset, f"building the fast copy failed: {e!r}")
    return FastHandle(policy, preset, fast, active=True)


ReadyCallback = Callable[[FastHandle, BaseException | None], None]


def warm_up_async(
    handle: FastHandle, example_batch: dict[str, Any], on_ready: ReadyCallback | None = None
) -> threading.Thread:
    """Warm the fast path in a daemon thread; returns it at once.

    An inactive handle serves stock until the warm-up finishes; then it turns active and
    `on_ready(handle, None)` is called from the warm-up thread. On failure the handle stays
    stock, the error is logged and warned about, and `on_ready(handle, error)` is called.
    """

    def run() -> None:
        error: BaseException | None = None
        try:
            handle.warm_up(example_batch)
            log.info("smolvla_fast %s warm in %.1f s", handle.preset.name, handle.warm_up_s or 0)
        except Exception as e:  # noqa: BLE001 - reported to the log, a warning and on_ready
            error = e
            handle.fallback_reason = f"warm-up failed: {e!r}"
            log.exception("smolvla_fast warm-up of %s failed; stock serves", handle.preset.name)
            warnings.warn(
                f"smolvla_fast: {handle.fallback_reason}; stock serves",
                FastPathWarning,
                stacklevel=1,
            )
            handle.restore()
        if on_ready is not None:
            on_ready(handle, error)

    thread = threading.Thread(target=run, name=f"smolvla-warm-{handle.preset.name}", daemon=True)
    thread.start()
    return thread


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
    "warm_up_async",
]
