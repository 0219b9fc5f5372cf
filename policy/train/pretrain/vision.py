"""Teach a from-scratch SmolVLA's vision encoder where the cubes are, before `lerobot-train`.

Trained from scratch on a few dozen demonstrations, SmolVLA's randomly initialised vision
encoder never learns to see the cubes: the action expert learns to continue the arm's own state
instead (the state alone predicts most of a demonstration's next actions), and from the home
pose, where only the image says where the cube is, it heads for the average place
(benchmarks/README.md, "Learning"). This module pretrains the encoder on labelled sim renders:
for each camera image and each cube colour, which of SmolVLA's 64 visual tokens (an 8 x 8 grid
of 16 px cells over the 128 px image, after SmolVLM's 2 x 2 pixel shuffle) holds the cube's
centre, or none (out of view), where in the image that token says the cube is, and at what
angle the cube's faces appear in the image (modulo 90 deg, as cos 4a and sin 4a: a cube looks
the same turned by a quarter); and, from the mean of all tokens, where each visible cube is.
The angle is what a grasp needs that the position does not: a policy trained on position
labels alone closes its jaws across the cube's corners (benchmarks/README.md, ninth session).
So the features of the token holding a cube
carry its absolute image position (SmolVLA's layers see token order only through a 1-D rotary
position, not the 8 x 8 grid), and so do the tokens together. The heads are linear layers on the
connector's output tokens, i.e. on exactly what SmolVLA's VLM layers receive.

`write_base` puts the pretrained vision encoder and connector into an otherwise random
`small` SmolVLA (`pretrained_model` directory) with the vision encoder frozen, which
`finetune --policy DIR` then trains on demonstrations.

Images are uint8 (N, H, W, 3) RGB, resized as SmolVLA resizes them (`resize_with_pad`) and
scaled to [-1, 1]; pixel coordinates (u, v) [px] are in the image as given; angles [rad] are
measured in the image, atan2(dv, du) of a cube's x edge (`scenes.camera.image_angle`).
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
    cube c in image n; `visible` (N, C) whether it is in front of the camera and in the image;
    `angle` (N, C) [rad] the image angle of cube c's x edge (NaN: not measurable), or None for
    views rendered before angles were labelled (then no angle is learned)."""

    images: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    angle: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[3] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"images must be uint8 (N, H, W, 3), got {self.images.shape}")
        want = (n, self.uv.shape[1])
        if self.uv.shape[:1] != (n,) or self.uv.shape[2:] != (2,) or self.visible.shape != want:
            raise ValueError(f"uv {self.uv.shape} / visible {self.visible.shape} do not fit N={n}")
        if self.angle is not None and self.angle.shape != want:
            raise ValueError(f"angle {self.angle.shape} does not fit (N, C) = {want}")

    def __len__(self) -> int:
        return len(self.images)

    def _take(self, sl: slice) -> CubeViews:
        angle = None if self.angle is None else self.angle[sl]
        return CubeViews(self.images[sl], self.uv[sl], self.visible[sl], angle)

    def camera(self, index: int, cameras: int = 2) -> CubeViews:
        """The views of camera `index` when `cameras` cameras alternate (0 top, 1 wrist)."""
        return self._take(slice(index, None, cameras))

    def split(self, held_out: float, align: int = 2) -> tuple[CubeViews, CubeViews]:
        """(first 1 - held_out, last held_out) of the views, in order; the cut falls on a
        multiple of `align` (2: a tick's top and wrist views stay together)."""
        cut = len(self) - max(align, round(held_out * len(self) / align) * align)
        return self._take(slice(None, cut)), self._take(slice(cut, None))

    def save(self, path: Path) -> None:
        extra = {} if self.angle is None else {"angle": self.angle}
        np.savez(path, images=self.images, uv=self.uv, visible=self.visible, **extra)

    @classmethod
    def load(cls, path: Path) -> CubeViews:
        with np.load(path) as z:
            angle = z["angle"] if "angle" in z.files else None
            return cls(z["images"], z["uv"], z["visible"], angle)


def grid_side(size: str = SIZE) -> int:
    """Visual tokens per image side (8 for `small`: 64 tokens)."""
    return int(math.isqrt(SIZES[size].image_seq_len))


def resize(images: np.ndarray, px: int) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, px, px) in [-1, 1], as SmolVLA feeds its encoder."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    return resize_with_pad(x, px, px, pad_value=0) * 2.0 - 1.0


def preprocess(images: np.ndarray, size: str = SIZE) -> torch.Tensor:
    """`resize` to the image size of backbone `size`."""
    return resize(images, SIZES[size].image_size)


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


def angle_targets(views: CubeViews) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (N, C, 2) float: cos 4a, sin 4a of each cube's image angle a; known (N, C) bool:
    visible with a measurable angle). All unknown when `views.angle` is None."""
    if views.angle is None:
        n, c = views.visible.shape
        return torch.zeros(n, c, 2), torch.zeros(n, c, dtype=torch.bool)
    a = np.nan_to_num(views.angle)
    target = np.stack([np.cos(4 * a), np.sin(4 * a)], axis=-1).astype(np.float32)
    known = views.visible & np.isfinite(views.angle)
    return torch.from_numpy(target), torch.from_numpy(known)


def quarter_turn_error(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|pred - truth| [rad] of angles modulo 90 deg, in [0, pi/4]."""
    d = np.mod(pred - truth + np.pi / 4, np.pi / 2) - np.pi / 4
    return np.abs(d)


class CubeFinder(nn.Module):
    """SmolVLM's vision encoder and connector with a per-token head: for each of C colours a
    logit that this token holds the cube, where (u, v in [0, 1]) it says the cube is and the
    cube's image angle (cos 4a, sin 4a); a learned "not in view" logit per colour; and where
    each cube is from the mean token."""

    def __init__(self, colors: int, size: str = SIZE, cache_dir: Path | None = None) -> None:
        super().__init__()
        self.size = size
        vlm = SmolVLMForConditionalGeneration(
            AutoConfig.from_pretrained(build_smolvlm_dir(size, cache_dir))
        )
        self.vision_model = vlm.model.vision_model
        self.connector = vlm.model.connector
        width = vlm.config.text_config.hidden_size
        self.colors = colors
        self.head = nn.Linear(width, colors * 5)
        self.null = nn.Parameter(torch.zeros(colors))
        self.pooled = nn.Linear(width, colors * 2)

    def forward(
        self, pixels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """pixels (B, 3, S, S) -> (logits (B, C, T + 1), where per token (B, C, T, 2), where
        from the mean token (B, C, 2), cos 4a and sin 4a per token (B, C, T, 2))."""
        tokens = self.connector(self.vision_model(pixel_values=pixels).last_hidden_state)
        out = self.head(tokens)  # (B, T, 5C)
        b, t, _ = out.shape
        c = self.colors
        logits = out[..., :c].transpose(1, 2)  # (B, C, T)
        logits = torch.cat([logits, self.null.expand(b, c).unsqueeze(-1)], dim=-1)
        where = torch.sigmoid(out[..., c : 3 * c].view(b, t, c, 2).transpose(1, 2))
        turn = torch.tanh(out[..., 3 * c :].view(b, t, c, 2).transpose(1, 2))
        pooled = torch.sigmoid(self.pooled(tokens.mean(1)).view(b, c, 2))
        return logits, where, pooled, turn


def _loss(
    finder: CubeFinder,
    pixels: torch.Tensor,
    cell: torch.Tensor,
    where: torch.Tensor,
    turn: torch.Tensor,
    known: torch.Tensor,
) -> torch.Tensor:
    """Cross-entropy of the token, L1 of where (per token and pooled), and L1 of (cos 4a,
    sin 4a) at the cube's own token where its angle is `known`."""
    logits, per_token, pooled, per_token_turn = finder(pixels)
    ce = nn.functional.cross_entropy(logits.flatten(0, 1), cell.flatten())
    t = logits.shape[-1] - 1
    seen = cell < t  # (B, C)
    if not seen.any():
        return ce
    idx = cell.clamp(max=t - 1)[..., None, None].expand(-1, -1, 1, 2)
    picked = per_token.gather(2, idx).squeeze(2)  # (B, C, 2)
    l1 = nn.functional.l1_loss
    loss = ce + 4.0 * (l1(picked[seen], where[seen]) + l1(pooled[seen], where[seen]))
    known = known & seen
    if known.any():
        angle = per_token_turn.gather(2, idx).squeeze(2)  # (B, C, 2)
        loss = loss + l1(angle[known], turn[known])
    return loss


@dataclass(frozen=True)
class Localisation:
    """How well a `CubeFinder` finds the cubes in held-out views."""

    cell_accuracy: float  # fraction of (view, colour) whose cell (or "not in view") is right
    visible_accuracy: float  # the same over visible cubes only
    median_error_px: float  # median distance [px] of predicted to true centre, visible cubes
    median_angle_error_deg: float  # median image-angle error [deg] (mod 90), visible cubes;
    # NaN when the views carry no angles. 22.5 is chance (a uniform guess).


@torch.no_grad()
def localise(finder: CubeFinder, views: CubeViews, batch: int = 64) -> Localisation:
    """Predicted against true cube centres on `views`."""
    finder.eval()
    grid = grid_side(finder.size)
    cell, _ = targets(views, grid)
    t = grid * grid
    cells, uvs, turns = [], [], []
    for i in range(0, len(views), batch):
        pixels = preprocess(views.images[i : i + batch], finder.size)
        logits, per_token, _, per_token_turn = finder(pixels)
        best = logits.argmax(-1)  # (B, C)
        idx = best.clamp(max=t - 1)[..., None, None].expand(-1, -1, 1, 2)
        cells.append(best.numpy())
        uvs.append(per_token.gather(2, idx).squeeze(2).numpy() * views.images.shape[2])
        turns.append(per_token_turn.gather(2, idx).squeeze(2).numpy())
    pred = np.concatenate(cells)
    uv = np.concatenate(uvs)
    turn = np.concatenate(turns)  # (N, C, 2): cos 4a, sin 4a
    truth = cell.numpy()
    vis = views.visible
    err = np.linalg.norm(uv - views.uv, axis=-1)[vis & (pred < t)]
    angle_err = np.array([])
    if views.angle is not None:
        found = vis & (pred < t) & np.isfinite(views.angle)
        pred_angle = np.arctan2(turn[..., 1], turn[..., 0]) / 4
        angle_err = np.rad2deg(quarter_turn_error(pred_angle, views.angle))[found]
    return Localisation(
        cell_accuracy=float((pred == truth).mean()),
        visible_accuracy=float((pred == truth)[vis].mean()) if vis.any() else float("nan"),
        median_error_px=float(np.median(err)) if err.size else float("nan"),
        median_angle_error_deg=float(np.median(angle_err)) if angle_err.size else float("nan"),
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
    size: str = SIZE,
) -> CubeFinder:
    """Train a `CubeFinder` of backbone `size` on `views` (AdamW, cosine decay after a 5%
    warm-up); `on_step(step, loss)` after each step. Images are resized per batch (all of them
    as float at 256 px would take 9 GB)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    finder = CubeFinder(views.uv.shape[1], size, cache_dir=cache_dir)
    cell, where = targets(views, grid_side(size))
    turn, known = angle_targets(views)
    opt = torch.optim.AdamW(finder.parameters(), lr=lr, weight_decay=1e-4)
    sched = warmup_cosine(opt, steps)
    finder.train()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(views), batch_size))
        pixels = preprocess(views.images[idx.numpy()], size)
        loss = _loss(finder, pixels, cell[idx], where[idx], turn[idx], known[idx])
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
    """A SmolVLA of `finder`'s size (policy, preprocessor, postprocessor): random weights
    except the vision encoder and connector, which come from `finder`. The vision encoder is frozen;
    `finetune --policy` trains the action expert at `lr`, and the VLM layers too unless
    `train_expert_only`."""
    config = make_smolvla_config(
        build_smolvlm_dir(finder.size, cache_dir),
        finder.size,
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
    "angle_targets",
    "localise",
    "make_base",
    "preprocess",
    "pretrain",
    "quarter_turn_error",
    "resize",
    "targets",
    "warmup_cosine",
    "write_base",
]
