"""A faster CPU inference path for lerobot's `SmolVLAPolicy`, as adapters (no installed edits).

`accelerate(policy, PRESETS["fast"])` returns a `FastHandle` that serves
`predict_action_chunk(batch, noise=None)` from an accelerated *copy* of the policy and leaves
the stock policy untouched (so stock keeps serving while the copy warms up, and `restore()` is
exact). The adapters, each switched by a `FastPreset` flag:

- `bf16`: weights in bfloat16 except `model.action_out_proj` (fp32, as the stock denoise step
  casts the expert output to fp32 before it); a forward pre-hook casts every Linear/Conv2d input
  to its weight dtype (noise, state and the time embedding arrive in fp32); the Euler
  integration stays fp32 (lerobot's own loop on fp32 noise and fp32 velocities).
- `patch_matmul`: SigLIP's patch-embedding Conv2d (kernel = stride = patch) as reshape +
  `F.linear` (same maths; oneDNN's bf16 conv is slow on this CPU).
- `sdpa`: `F.scaled_dot_product_attention` replaces lerobot's eager attention in the VLM and the
  expert (the SigLIP tower already runs transformers' SDPA).
- `vision_batch`: all cameras through SigLIP in one batched call (lerobot embeds them one by
  one); lerobot's own `embed_prefix` still assembles the prefix.
- `compile_vision`, `compile_denoise`: `torch.compile` of the SigLIP encoder and of
  `VLAFlowMatching.denoise_step` (tens of seconds per input shape: warm them up with
  `warm_up_async`, stock serves meanwhile).
- `num_steps`, `image_pad`: fewer Euler steps or a smaller SigLIP input [px] (not equivalent:
  see each preset's `deviation`).

Every adapter first checks that the lerobot internals it relies on look as expected
(`EXPECTED`: attributes, types, signatures, source snippets). If any check fails, the handle
falls back to stock with a loud `warnings.warn` (and a log line) naming what changed.
Pinned to lerobot `PINNED_LEROBOT` (requirements.lock); another version warns.

Equivalence is measured as relative error ||fast - stock|| / ||stock|| (Frobenius norm over
the whole chunk) of the *unnormalised* actions against the stock fp32 chunk for the same
weights, inputs and `noise` tensor.
"""

from __future__ import annotations

import copy
import inspect
import logging
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Final, NamedTuple

import lerobot
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.smolvla import SmolVLAPolicy
from torch import Tensor, nn

log = logging.getLogger(__name__)

PINNED_LEROBOT: Final = "0.6.1"  # the lerobot version in requirements.lock
_MASK_NEG: Final = -1e30  # additive mask; not finfo.min, so score + mask stays finite in bf16


class FastPathWarning(UserWarning):
    """An adapter could not attach (lerobot/transformers internals changed): stock is used."""


# ---- presets ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class FastPreset:
    """What the fast path changes. `num_steps` / `image_pad` [px] of None keep the config's."""

    name: str
    bf16: bool = False
    patch_matmul: bool = False
    sdpa: bool = False
    vision_batch: bool = False
    compile_vision: bool = False
    compile_denoise: bool = False
    num_steps: int | None = None  # Euler flow steps (stock 10)
    image_pad: int | None = None  # square SigLIP input [px] (stock 512)
    deviation: str = "exact (stock)"  # measured rel. error vs stock fp32, full size

    def __post_init__(self) -> None:
        if self.num_steps is not None and self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if self.image_pad is not None and (self.image_pad <= 0 or self.image_pad % 64):
            raise ValueError(
                f"image_pad must be a positive multiple of 64 [px] (patch 16 x pixel-shuffle 4), "
                f"got {self.image_pad}; e.g. 512, 384, 256"
            )

    @property
    def needs_warm_up(self) -> bool:
        """True when the first call compiles (the handle serves stock until warmed up)."""
        return self.compile_vision or self.compile_denoise

    @property
    def is_stock(self) -> bool:
        """True when nothing is changed (the handle just calls the stock policy)."""
        return self == FastPreset(self.name, deviation=self.deviation)


_FAST: Final = FastPreset("fast", bf16=True, patch_matmul=True, sdpa=True, deviation="")
#: Presets by name; `deviation` is the full-size figure from benchmarks/smolvla_fast_latency.py.
PRESETS: Final[dict[str, FastPreset]] = {
    "stock": FastPreset("stock"),
    "fast": replace(_FAST, deviation="0.27% rel. error (equivalent, <= 1%)"),
    "fast-vbatch": replace(
        _FAST,
        name="fast-vbatch",
        vision_batch=True,
        deviation="< 1% (tiny test; full size not run)",
    ),
    "fast-compile": replace(
        _FAST,
        name="fast-compile",
        vision_batch=True,
        compile_vision=True,
        compile_denoise=True,
        deviation="not measured (compiled bf16; tiny smoke run only)",
    ),
    "fast-5steps": replace(
        _FAST, name="fast-5steps", num_steps=5, deviation="3.6% rel. error (random weights)"
    ),
    "fast-3steps": replace(
        _FAST, name="fast-3steps", num_steps=3, deviation="4.5% rel. error (random weights)"
    ),
    "fast-384": replace(
        _FAST, name="fast-384", image_pad=384, deviation="18% rel. error (random weights)"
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


# ---- what the adapters expect of lerobot's internals ----------------------------------------
class Expect(NamedTuple):
    """One expectation on an attribute reached from the `SmolVLAPolicy` by `path`."""

    path: str  # dotted attribute path, e.g. "model.action_out_proj"
    kind: type | None = None  # isinstance check
    params: tuple[str, ...] | None = None  # leading parameter names of a callable, in order
    source: tuple[str, ...] = ()  # snippets the callable's source must contain


_VWE: Final = "model.vlm_with_expert"
_VISION: Final = f"{_VWE}.vlm.model.vision_model"
EXPECTED: dict[str, tuple[Expect, ...]] = {
    "bf16": (
        Expect("model.action_out_proj", nn.Linear),
        Expect(
            "model.denoise_step",
            params=("prefix_pad_masks", "past_key_values", "x_t", "timestep"),
            source=("suffix_out.to(dtype=torch.float32)", "self.action_out_proj(suffix_out)"),
        ),
        Expect(f"{_VWE}.embed_image", source=("vision_model.dtype",)),
    ),
    "patch_matmul": (Expect(f"{_VISION}.embeddings.patch_embedding", nn.Conv2d),),
    "sdpa": (
        Expect(f"{_VWE}.get_attention_interface", params=()),
        Expect(
            f"{_VWE}.eager_attention_forward",
            params=(
                "attention_mask",
                "batch_size",
                "head_dim",
                "query_states",
                "key_states",
                "value_states",
            ),
        ),
        Expect(f"{_VWE}.forward_attn_layer", source=("self.get_attention_interface()",)),
        Expect(f"{_VWE}.forward_cross_attn_layer", source=("self.get_attention_interface()",)),
        Expect(f"{_VWE}.num_attention_heads", int),
        Expect(f"{_VWE}.num_key_value_heads", int),
    ),
    "vision_batch": (
        Expect(
            "model.embed_prefix",
            params=("images", "img_masks", "lang_tokens", "lang_masks", "state"),
            source=("self.vlm_with_expert.embed_image(img)",),
        ),
        Expect("model.sample_actions", source=("self.embed_prefix(",)),
        Expect(f"{_VWE}.embed_image", params=("image",)),
    ),
    "compile_vision": (Expect(f"{_VISION}.encoder", nn.Module),),
    "compile_denoise": (
        Expect("model.sample_actions", source=("self.denoise_step(",)),
        Expect("model.denoise_step"),
    ),
    "num_steps": (Expect("model.sample_actions", source=("self.config.num_steps",)),),
    "image_pad": (Expect("prepare_images", source=("self.config.resize_imgs_with_padding",)),),
    "copy": (Expect("config"), Expect("model.config")),
}


def _resolve(root: Any, path: str) -> Any:
    obj = root
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _check(root: Any, exp: Expect) -> str | None:
    """None when `exp` holds on `root`, else what differs (one line)."""
    try:
        obj = _resolve(root, exp.path)
    except AttributeError as e:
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


def _patch_conv_problem(conv: nn.Conv2d) -> str | None:
    p = conv.kernel_size
    ok = (
        conv.stride == p
        and conv.groups == 1
        and conv.dilation == (1, 1)
        and conv.padding in ("valid", (0, 0))
        and conv.padding_mode == "zeros"
    )
    return None if ok else f"patch_embedding is not a kernel=stride patchifier: {conv}"


def _adapters(preset: FastPreset) -> list[str]:
    names = ["copy"]
    for flag in (
        "bf16",
        "patch_matmul",
        "sdpa",
        "vision_batch",
        "compile_vision",
        "compile_denoise",
    ):
        if getattr(preset, flag):
            names.append(flag)
    if preset.num_steps is not None:
        names.append("num_steps")
    if preset.image_pad is not None:
        names.append("image_pad")
    return names


def check_internals(policy: SmolVLAPolicy, preset: FastPreset) -> list[str]:
    """What the preset's adapters find changed in `policy`'s internals ([] = all as expected)."""
    problems = []
    for name in _adapters(preset):
        for exp in EXPECTED[name]:
            why = _check(policy, exp)
            if why is not None:
                problems.append(f"[{name}] {why}")
    if preset.patch_matmul and not any("patch_matmul" in p for p in problems):
        why = _patch_conv_problem(_resolve(policy, f"{_VISION}.embeddings.patch_embedding"))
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


# ---- the adapters ----------------------------------------------------------------------------
def _keep_fp32(name: str) -> bool:
    return name.startswith("model.action_out_proj.")


def _copy_policy(policy: SmolVLAPolicy, dtype: torch.dtype | None) -> SmolVLAPolicy:
    """A deep copy of `policy` with float parameters in `dtype` (None: unchanged).

    Parameters are cast while copying (no transient fp32 copy). Hook dicts are copied shallowly,
    so hooks registered on the stock modules (e.g. a backend's vision timer) also fire on the
    copy, and their owners are not deep-copied.
    """
    memo: dict[int, Any] = {}
    for name, p in policy.named_parameters():
        if dtype is not None and p.is_floating_point() and not _keep_fp32(name):
            memo[id(p)] = nn.Parameter(p.detach().to(dtype), requires_grad=False)
    for m in policy.modules():
        for attr, value in vars(m).items():
            if attr.endswith("hooks") and isinstance(value, dict):
                memo[id(value)] = type(value)(value)
    fast = copy.deepcopy(policy, memo)
    fast.eval()
    return fast


def _cast_input_hook(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
    """Forward pre-hook: cast a Linear/Conv2d input to the module's weight dtype."""
    x = args[0]
    if isinstance(x, Tensor) and x.dtype != module.weight.dtype:
        return (x.to(module.weight.dtype), *args[1:])
    return None


def _add_cast_hooks(policy: nn.Module) -> int:
    """Register `_cast_input_hook` on every Linear/Conv2d; returns how many."""
    n = 0
    for m in policy.modules():
        if isinstance(m, nn.Linear | nn.Conv2d):
            m.register_forward_pre_hook(_cast_input_hook)
            n += 1
    return n


class PatchLinear(nn.Module):
    """A kernel=stride Conv2d as reshape + `F.linear`, returning the conv's (B, E, H/p, W/p)
    as a strided view, so `flatten(2).transpose(1, 2)` yields (B, N, E) without a copy."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        self.patch = int(conv.kernel_size[0])  # [px]
        out_ch = conv.out_channels
        self.weight = nn.Parameter(conv.weight.detach().reshape(out_ch, -1), requires_grad=False)
        self.bias = None if conv.bias is None else conv.bias  # (E,)

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape  # (B, C, H, W)
        p = self.patch
        hp, wp = h // p, w // p
        x = x.reshape(b, c, hp, p, wp, p).permute(0, 2, 4, 1, 3, 5)  # (B, hp, wp, C, p, p)
        x = x.reshape(b, hp * wp, c * p * p).to(self.weight.dtype)  # (B, N, C*p*p)
        y = F.linear(x, self.weight, self.bias)  # (B, N, E)
        return y.view(b, hp, wp, -1).permute(0, 3, 1, 2)  # (B, E, hp, wp), strided view


def _use_patch_matmul(policy: SmolVLAPolicy) -> None:
    emb = _resolve(policy, f"{_VISION}.embeddings")
    emb.patch_embedding = PatchLinear(emb.patch_embedding)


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


def _use_sdpa(policy: SmolVLAPolicy) -> None:
    vwe = _resolve(policy, _VWE)
    attend = make_sdpa_attention(vwe.num_attention_heads, vwe.num_key_value_heads)
    vwe.get_attention_interface = lambda: attend  # instance attribute shadows the method


def _use_vision_batch(policy: SmolVLAPolicy) -> None:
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


def _use_compile_vision(policy: SmolVLAPolicy) -> None:
    vision = _resolve(policy, _VISION)
    vision.encoder = torch.compile(vision.encoder, dynamic=False)


def _use_compile(policy: SmolVLAPolicy) -> None:
    model = policy.model
    model.denoise_step = torch.compile(model.denoise_step, dynamic=False)


def _set_num_steps(policy: SmolVLAPolicy, num_steps: int) -> None:
    policy.config.num_steps = int(num_steps)


def _set_image_pad(policy: SmolVLAPolicy, pad: int) -> None:
    policy.config.resize_imgs_with_padding = (int(pad), int(pad))


def _build_fast(policy: SmolVLAPolicy, preset: FastPreset) -> SmolVLAPolicy:
    """The accelerated copy (internals already checked)."""
    fast = _copy_policy(policy, torch.bfloat16 if preset.bf16 else None)
    if fast.model.config is not fast.config or fast.config is policy.config:
        raise RuntimeError("the copied policy does not own one config of its own")
    if preset.patch_matmul:
        _use_patch_matmul(fast)
    if preset.bf16:
        _add_cast_hooks(fast)
    if preset.sdpa:
        _use_sdpa(fast)
    if preset.vision_batch:
        _use_vision_batch(fast)
    if preset.compile_vision:
        _use_compile_vision(fast)
    if preset.num_steps is not None:
        _set_num_steps(fast, preset.num_steps)
    if preset.image_pad is not None:
        _set_image_pad(fast, preset.image_pad)
    if preset.compile_denoise:
        _use_compile(fast)
    return fast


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
        """Run the fast copy once on `example_batch` (compiling if the preset does), then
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

    The stock policy is not modified. Presets without compilation are active at once; with
    `compile_vision` / `compile_denoise` the handle serves stock until `warm_up` or
    `warm_up_async` finishes. When an adapter's expectations fail, it warns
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
    return FastHandle(policy, preset, fast, active=not preset.needs_warm_up)


ReadyCallback = Callable[[FastHandle, BaseException | None], None]


def warm_up_async(
    handle: FastHandle, example_batch: dict[str, Any], on_ready: ReadyCallback | None = None
) -> threading.Thread:
    """Warm (and compile) the fast path in a daemon thread; returns it at once.

    Stock serves until the warm-up finishes; then the handle turns active and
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
