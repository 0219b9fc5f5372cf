"""The fast path's presets: which adapters a `FastPreset` switches on, and the named presets.

A preset's `deviation` is its measured relative error against stock fp32 at full size
(benchmarks/smolvla_fast_latency.py). Image sizes are [px]; `num_steps` counts Euler flow steps.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Final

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


__all__ = ["PRESETS", "FastPreset", "get_preset"]
