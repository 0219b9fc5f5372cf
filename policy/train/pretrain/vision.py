"""Teach a from-scratch SmolVLA's vision encoder where the cubes are, before `lerobot-train`.

Trained from scratch on a few dozen demonstrations, SmolVLA's randomly initialised vision
encoder never learns to see the cubes: the action expert learns to continue the arm's own state
instead (the state alone predicts most of a demonstration's next actions), and from the home
pose, where only the image says where the cube is, it heads for the average place
(benchmarks/README.md, "Learning"). This module pretrains the encoder on labelled sim renders:
for each camera image and each cube colour, which of SmolVLA's 64 visual tokens (an 8 x 8 grid
of 16 px cells over the 128 px image, after SmolVLM's 2 x 2 pixel shuffle) holds the cube's
centre, or none (out of view), and where in the image that token says the cube is; and, from
the mean of all tokens, where each visible cube is. So the features of the token holding a cube
carry its absolute image position (SmolVLA's layers see token order only through a 1-D rotary
position, not the 8 x 8 grid), and so do the tokens together. The heads are linear layers on the
connector's output tokens, i.e. on exactly what SmolVLA's VLM layers receive.

`write_base` puts the pretrained vision encoder and connector into an otherwise random
`small` SmolVLA (`pretrained_model` directory) with the vision encoder frozen, which
`finetune --policy DIR` then trains on demonstrations.

Images are uint8 (N, H, W, 3) RGB, resized as SmolVLA resizes them (`resize_with_pad`) and
scaled to [-1, 1]; pixel coordinates (u, v) [px] are in the image as given.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.common.vla_utils import resize_with_pad
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.processor import PolicyProcessorPipeline
from torch import nn
from transformers import AutoConfig, SmolVLMForConditionalGeneration

from policy.smolvla.offline import (
    SIZES,
    build_smolvlm_dir,
    make_random_policy,
    make_smolvla_config,
    save_pretrained_model,
)

SIZE = "small"  # the SmolVLM shape this pretrains (`policy.smolvla.offline.SIZES`)


@dataclass(frozen=True)
class CubeViews:
    """Labelled camera images: `images` uint8 (N, H, W, 3); `uv` (N, C, 2) [px] the centre of
    cube c in image n; `visible` (N, C) whether it is in front of the camera and in the image."""

    images: np.ndarray
    uv: np.ndarray
    visible: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[3] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"images must be uint8 (N, H, W, 3), got {self.images.shape}")
        want = (n, self.uv.shape[1])
        if self.uv.shape[:1] != (n,) or self.uv.shape[2:] != (2,) or self.visible.shape != want:
            raise ValueError(f"uv {self.uv.shape} / visible {self.visible.shape} do not fit N={n}")

    def __len__(self) -> int:
        return len(self.images)

    def split(self, held_out: float, align: int = 2) -> tuple[CubeViews, CubeViews]:
        """(first 1 - held_out, last held_out) of the views, in order; the cut falls on a
        multiple of `align` (2: a tick's top and wrist views stay together)."""
        cut = len(self) - max(align, round(held_out * len(self) / align) * align)
        a = CubeViews(self.images[:cut], self.uv[:cut], self.visible[:cut])
        b = CubeViews(self.images[cut:], self.uv[cut:], self.visible[cut:])
        return a, b

    def save(self, path: Path) -> None:
        np.savez(path, images=self.images, uv=self.uv, visible=self.visible)

    @classmethod
    def load(cls, path: Path) -> CubeViews:
        with np.load(path) as z:
            return cls(z["images"], z["uv"], z["visible"])


def grid_side(size: str = SIZE) -> int:
    """Visual tokens per image side (8 for `small`: 64 tokens)."""
    return int(math.isqrt(SIZES[size].image_seq_len))


def preprocess(images: np.ndarray, size: str = SIZE) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, S, S) in [-1, 1], as SmolVLA feeds its encoder."""
    s = SIZES[size].image_size
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    return resize_with_pad(x, s, s, pad_value=0) * 2.0 - 1.0


def targets(views: CubeViews, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(cell (N, C) long: token index row * grid + col, `grid**2` when not visible;
    where (N, C, 2) float: (u, v) / image size, in [0, 1]) of every cube in every view.

    Assumes square images resized without padding (256 -> 128 here)."""
    h, w = views.images.shape[1:3]
    if h != w:
        raise ValueError(f"square images only, got {h}x{w}")
    pos = views.uv / w * grid  # (N, C, 2) in cells
    col = np.clip(np.floor(pos[..., 0]), 0, grid - 1)
    row = np.clip(np.floor(pos[..., 1]), 0, grid - 1)
    cell = np.where(views.visible, row * grid + col, grid * grid).astype(np.int64)
    where = (views.uv / w).clip(0, 1).astype(np.float32)
    return torch.from_numpy(cell), torch.from_numpy(where)


class CubeFinder(nn.Module):
    """SmolVLM's vision encoder and connector with a per-token head: for each of C colours a
    logit that this token holds the cube and where (u, v in [0, 1]) it says the cube is; a
    learned "not in view" logit per colour; and where each cube is from the mean token."""

    def __init__(self, colors: int, size: str = SIZE, cache_dir: Path | None = None) -> None:
        super().__init__()
        vlm = SmolVLMForConditionalGeneration(
            AutoConfig.from_pretrained(build_smolvlm_dir(size, cache_dir))
        )
        self.vision_model = vlm.model.vision_model
        self.connector = vlm.model.connector
        width = vlm.config.text_config.hidden_size
        self.colors = colors
        self.head = nn.Linear(width, colors * 3)
        self.null = nn.Parameter(torch.zeros(colors))
        self.pooled = nn.Linear(width, colors * 2)

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """pixels (B, 3, S, S) -> (logits (B, C, T + 1), where per token (B, C, T, 2), where
        from the mean token (B, C, 2))."""
        tokens = self.connector(self.vision_model(pixel_values=pixels).last_hidden_state)
        out = self.head(tokens)  # (B, T, 3C)
        b, t, _ = out.shape
        c = self.colors
        logits = out[..., :c].transpose(1, 2)  # (B, C, T)
        logits = torch.cat([logits, self.null.expand(b, c).unsqueeze(-1)], dim=-1)
        where = torch.sigmoid(out[..., c:].view(b, t, c, 2).transpose(1, 2))
        pooled = torch.sigmoid(self.pooled(tokens.mean(1)).view(b, c, 2))
        return logits, where, pooled


def _loss(
    finder: CubeFinder, pixels: torch.Tensor, cell: torch.Tensor, where: torch.Tensor
) -> torch.Tensor:
    logits, per_token, pooled = finder(pixels)
    ce = nn.functional.cross_entropy(logits.flatten(0, 1), cell.flatten())
    t = logits.shape[-1] - 1
    seen = cell < t  # (B, C)
    if not seen.any():
        return ce
    idx = cell.clamp(max=t - 1)[..., None, None].expand(-1, -1, 1, 2)
    picked = per_token.gather(2, idx).squeeze(2)  # (B, C, 2)
    l1 = nn.functional.l1_loss
    return ce + 4.0 * (l1(picked[seen], where[seen]) + l1(pooled[seen], where[seen]))


@dataclass(frozen=True)
class Localisation:
    """How well a `CubeFinder` finds the cubes in held-out views."""

    cell_accuracy: float  # fraction of (view, colour) whose cell (or "not in view") is right
    visible_accuracy: float  # the same over visible cubes only
    median_error_px: float  # median distance [px] of predicted to true centre, visible cubes


@torch.no_grad()
def localise(finder: CubeFinder, views: CubeViews, batch: int = 64) -> Localisation:
    """Predicted against true cube centres on `views`."""
    finder.eval()
    grid = grid_side()
    cell, _ = targets(views, grid)
    t = grid * grid
    cells, uvs = [], []
    for i in range(0, len(views), batch):
        logits, per_token, _ = finder(preprocess(views.images[i : i + batch]))
        best = logits.argmax(-1)  # (B, C)
        idx = best.clamp(max=t - 1)[..., None, None].expand(-1, -1, 1, 2)
        cells.append(best.numpy())
        uvs.append(per_token.gather(2, idx).squeeze(2).numpy() * views.images.shape[2])
    pred = np.concatenate(cells)
    uv = np.concatenate(uvs)
    truth = cell.numpy()
    vis = views.visible
    err = np.linalg.norm(uv - views.uv, axis=-1)[vis & (pred < t)]
    return Localisation(
        cell_accuracy=float((pred == truth).mean()),
        visible_accuracy=float((pred == truth)[vis].mean()) if vis.any() else float("nan"),
        median_error_px=float(np.median(err)) if err.size else float("nan"),
    )


def warmup_cosine(opt: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """The learning rate of `opt` warmed up linearly over 5% of `steps`, then cosine to 0."""
    warm = max(1, steps // 20)
    return torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / steps))),
    )


def pretrain(
    views: CubeViews,
    steps: int = 3000,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    cache_dir: Path | None = None,
    on_step: Callable[[int, float], None] | None = None,
) -> CubeFinder:
    """Train a `CubeFinder` on `views` (AdamW, cosine decay after a 5% warm-up); `on_step(step,
    loss)` after each step. Images are resized once, up front."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    finder = CubeFinder(views.uv.shape[1], cache_dir=cache_dir)
    pixels = torch.cat([preprocess(views.images[i : i + 256]) for i in range(0, len(views), 256)])
    cell, where = targets(views, grid_side())
    opt = torch.optim.AdamW(finder.parameters(), lr=lr, weight_decay=1e-4)
    sched = warmup_cosine(opt, steps)
    finder.train()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(views), batch_size))
        loss = _loss(finder, pixels[idx], cell[idx], where[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if on_step is not None:
            on_step(step + 1, loss.item())
    finder.eval()
    return finder


def make_base(
    finder: CubeFinder,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    lr: float = 1e-3,
    train_expert_only: bool = False,
    cache_dir: Path | None = None,
    seed: int = 0,
) -> tuple[SmolVLAPolicy, PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """A `small` SmolVLA (policy, preprocessor, postprocessor): random weights except the
    vision encoder and connector, which come from `finder`. The vision encoder is frozen;
    `finetune --policy` trains the action expert at `lr`, and the VLM layers too unless
    `train_expert_only`."""
    config = make_smolvla_config(
        build_smolvlm_dir(SIZE, cache_dir),
        SIZE,
        freeze_vision_encoder=True,
        train_expert_only=train_expert_only,
        optimizer_lr=lr,
    )
    policy, pre, post = make_random_policy(config, dataset_stats, seed)
    vlm = policy.model.vlm_with_expert.get_vlm_model()
    vlm.vision_model.load_state_dict(finder.vision_model.state_dict())
    vlm.connector.load_state_dict(finder.connector.state_dict())
    return policy, pre, post


def write_base(out_dir: Path, finder: CubeFinder, **kwargs: Any) -> Path:
    """`make_base(finder, **kwargs)` saved as a lerobot `pretrained_model` at `out_dir`."""
    return save_pretrained_model(out_dir, *make_base(finder, **kwargs))


__all__ = [
    "CubeFinder",
    "CubeViews",
    "Localisation",
    "localise",
    "make_base",
    "preprocess",
    "pretrain",
    "targets",
    "warmup_cosine",
    "write_base",
]
