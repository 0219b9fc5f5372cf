"""Teach a small SmolVLA's VLM layers which cube an instruction names, before `lerobot-train`.

With its vision encoder pretrained (`policy.train.pretrain.vision`), a small SmolVLA trained on
demos of one colour learns to reach that cube on new layouts, but trained on all three colours
it heads for the average place: its randomly initialised VLM layers never learn, from a few
dozen demos, to bind the colour word of "put the blue cube in the bin" to the visual tokens of
the blue cube (benchmarks/README.md, "Learning, fifth session"). SmolVLA's own base gets that
binding from SmolVLM's image-text pretraining; offline we have none, so this module makes a
small one: on labelled sim renders (both cameras of one tick, as SmolVLA sees them), with a
random task instruction, the VLM layers must say where the cube to pick is (and for `stack`,
the cube to place it on) in both images, from the instruction's tokens alone.

The heads read the residual stream *entering* each of the VLM's later layers at the
instruction's tokens (mean over the instruction): SmolVLA's action expert attends to every VLM
layer's keys and values, which are computed from those inputs; the last layer's output is
never read. The prefix is built by lerobot's own `VLAFlowMatching.embed_prefix` and run by
`SmolVLMWithExpertModel.forward` exactly as at inference (images and language attend to each
other, never to the state token), so what is learned is what the policy computes.

Image positions (u, v) are in [0, 1] of the 256 px render; losses are L1 on them and binary
cross-entropy on "in view".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy, make_att_2d_masks
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import nn

from policy.features import CAMERAS, image_key
from policy.train.pretrain.vision import CubeViews, resize, warmup_cosine
from scenes.tabletop import CUBE_COLORS
from scenes.tasks import PickPlace, Stack

SLOTS = 2  # targets per instruction: the cube to pick; the cube to place it on (stack only)
OUTS = 6  # per slot: top (u, v), wrist (u, v), logits "in view" top / wrist


@dataclass(frozen=True)
class Instruction:
    """One task instruction: its text and the cube index (into `CUBE_COLORS`) of each slot
    (-1: none, e.g. the bin of `pick_place`)."""

    text: str
    pick: int
    place: int


def instructions() -> list[Instruction]:
    """Every way of asking `pick_place(c)` and `stack(a, b)` of the scene's cubes."""
    out = []
    for i, c in enumerate(CUBE_COLORS):
        out += [Instruction(t, i, -1) for t in PickPlace(c).instructions()]
    for i, a in enumerate(CUBE_COLORS):
        for j, b in enumerate(CUBE_COLORS):
            if i != j:
                out += [Instruction(t, i, j) for t in Stack(a, b).instructions()]
    return out


def tokenize(pre: PolicyProcessorPipeline, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens (N, L) long, mask (N, L) bool) of `texts` through the policy's own preprocessor
    (its newline and tokenizer steps), right-padded to the longest."""
    rows = []
    for text in texts:
        obs: dict[str, object] = {OBS_STATE: torch.zeros(6), "task": text}
        for cam in CAMERAS:
            obs[image_key(cam)] = torch.zeros(3, 8, 8)
        batch = pre(obs)
        mask = batch[OBS_LANGUAGE_ATTENTION_MASK][0].bool()
        rows.append(batch[OBS_LANGUAGE_TOKENS][0][mask])
    width = max(len(r) for r in rows)
    tokens = torch.zeros(len(rows), width, dtype=torch.long)
    mask = torch.zeros(len(rows), width, dtype=torch.bool)
    for n, r in enumerate(rows):
        tokens[n, : len(r)] = r
        mask[n, : len(r)] = True
    return tokens, mask


class GroundingHeads(nn.Module):
    """A linear head per read layer: the mean instruction token -> SLOTS x OUTS numbers."""

    def __init__(self, width: int, layers: tuple[int, ...]) -> None:
        super().__init__()
        self.layers = layers
        self.heads = nn.ModuleList(nn.Linear(width, SLOTS * OUTS) for _ in layers)


@torch.no_grad()
def embed_images(policy: SmolVLAPolicy, images: np.ndarray, batch: int = 128) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> (N, 64, width): SmolVLA's `embed_image` (vision encoder and
    connector, both frozen while grounding), computed once for all renders."""
    vlm = policy.model.vlm_with_expert
    px = policy.config.resize_imgs_with_padding[0]
    parts = [
        vlm.embed_image(resize(images[i : i + batch], px)) for i in range(0, len(images), batch)
    ]
    return torch.cat(parts)


def prefix(
    policy: SmolVLAPolicy, images: list[torch.Tensor], tokens: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(embeddings, pad mask, attention mask) of the prefix [images..., instruction, state]:
    lerobot's `VLAFlowMatching.embed_prefix` from already embedded images (`embed_images`),
    for the configuration built here (no image special tokens, no prefix padding); the state
    token is zero, and nothing before it attends to it."""
    cfg = policy.config
    if cfg.add_image_special_tokens or cfg.prefix_length > 0:
        raise ValueError("grounding expects no image special tokens and no prefix padding")
    model = policy.model
    b = tokens.shape[0]
    width = images[0].shape[-1]
    lang = model.vlm_with_expert.embed_language_tokens(tokens)
    state = model.state_proj(torch.zeros(b, cfg.max_state_dim))[:, None]
    embs = torch.cat([*(i * math.sqrt(width) for i in images), lang * math.sqrt(width), state], 1)
    ones = [torch.ones(b, i.shape[1], dtype=torch.bool) for i in images]
    pad = torch.cat([*ones, mask, torch.ones(b, 1, dtype=torch.bool)], 1)
    att = torch.zeros(b, embs.shape[1], dtype=torch.bool)
    att[:, -1] = True
    return embs, pad, att


def prefix_streams(
    policy: SmolVLAPolicy,
    images: list[torch.Tensor],
    tokens: torch.Tensor,
    mask: torch.Tensor,
    layers: tuple[int, ...],
) -> list[torch.Tensor]:
    """The residual stream (B, prefix, width) entering each of `layers` of the VLM, run by
    lerobot's `SmolVLMWithExpertModel.forward` as the inference prefill runs it."""
    embs, pad, att = prefix(policy, images, tokens, mask)
    vlm = policy.model.vlm_with_expert
    text_layers = vlm.get_vlm_model().text_model.layers
    seen: dict[int, torch.Tensor] = {}
    hooks = [
        text_layers[k].input_layernorm.register_forward_pre_hook(
            lambda _m, args, k=k: seen.__setitem__(k, args[0])
        )
        for k in layers
    ]
    try:
        vlm.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
    finally:
        for h in hooks:
            h.remove()
    return [seen[k] for k in layers]


def _targets(
    views: CubeViews, ticks: np.ndarray, which: list[Instruction], picks: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (B, SLOTS, OUTS), weight (B, SLOTS, OUTS)) for ticks (indices of top views;
    the wrist view follows) and instruction indices `picks`."""
    b = len(ticks)
    target = np.zeros((b, SLOTS, OUTS), np.float32)
    weight = np.zeros((b, SLOTS, OUTS), np.float32)
    size = views.images.shape[2]
    for n, (t, p) in enumerate(zip(ticks, picks, strict=True)):
        ins = which[p]
        for s, cube in enumerate((ins.pick, ins.place)):
            if cube < 0:
                continue
            for cam in range(2):
                v = t + cam
                seen = bool(views.visible[v, cube])
                target[n, s, 4 + cam] = float(seen)
                weight[n, s, 4 + cam] = 1.0
                if seen:
                    target[n, s, 2 * cam : 2 * cam + 2] = views.uv[v, cube] / size
                    weight[n, s, 2 * cam : 2 * cam + 2] = 1.0
    return torch.from_numpy(target), torch.from_numpy(weight)


def _loss(out: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    uv = (torch.sigmoid(out[..., :4]) - target[..., :4]).abs() * weight[..., :4]
    bce = nn.functional.binary_cross_entropy_with_logits(
        out[..., 4:], target[..., 4:], weight=weight[..., 4:], reduction="sum"
    )
    return 4.0 * uv.sum() / weight[..., :4].sum().clamp(min=1) + bce / weight[..., 4:].sum().clamp(
        min=1
    )


@dataclass(frozen=True)
class Grounding:
    """How well the VLM names where the instructed cube is, on held-out renders."""

    median_error_px: float  # [px] of the pick cube in the top image (256 px)
    within_cube: float  # fraction of pick-cube predictions (top image) within 12 px
    closest_is_named: float  # fraction where the prediction is nearest the named cube


class Grounder:
    """Trains the VLM layers (and token embeddings) of `policy` in place; the vision encoder
    and connector stay as they are."""

    def __init__(
        self, policy: SmolVLAPolicy, pre: PolicyProcessorPipeline, layers: tuple[int, ...] = ()
    ) -> None:
        self.policy = policy
        vlm = policy.model.vlm_with_expert.get_vlm_model()
        n = len(vlm.text_model.layers)
        self.layers = layers or tuple(range(max(1, n - 2), n))
        self.which = instructions()
        self.tokens, self.mask = tokenize(pre, [w.text for w in self.which])
        self.heads = GroundingHeads(vlm.config.text_config.hidden_size, self.layers)
        frozen = ("vision_model", "connector")
        self.trained = [p for n, p in vlm.named_parameters() if not n.startswith(frozen)]

    def _forward(
        self, embedded: torch.Tensor, ticks: np.ndarray, picks: np.ndarray
    ) -> torch.Tensor:
        """(B, layers, SLOTS, OUTS) raw head outputs; `embedded` from `embed_images`."""
        images = [embedded[ticks + cam] for cam in range(len(CAMERAS))]
        tokens, mask = self.tokens[picks], self.mask[picks]
        streams = prefix_streams(self.policy, images, tokens, mask, self.layers)
        start = sum(i.shape[1] for i in images)  # images, then the instruction, then state
        m = mask.float()[..., None]
        outs = []
        for head, h in zip(self.heads.heads, streams, strict=True):
            text = h[:, start : start + tokens.shape[1]]
            pooled = (text * m).sum(1) / m.sum(1)
            outs.append(head(pooled).view(-1, SLOTS, OUTS))
        return torch.stack(outs, dim=1)

    def train(
        self,
        views: CubeViews,
        steps: int,
        batch_size: int = 32,
        lr: float = 3e-3,
        seed: int = 0,
        on_step: Callable[[int, float], None] | None = None,
    ) -> None:
        """AdamW with a cosine decay after a 5% warm-up; `on_step(step, loss)` after each.
        3000 steps at lr 3e-3 (13 min on one core) named the right cube in 81% of held-out
        renders, against 48% at lr 1e-3 (benchmarks/README.md, "Learning, sixth session")."""
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        ticks_all = np.arange(0, len(views), len(CAMERAS))
        for p in self.trained:  # a base saved with train_expert_only has them frozen
            p.requires_grad_(True)
        params = self.trained + list(self.heads.parameters())
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
        sched = warmup_cosine(opt, steps)
        embedded = embed_images(self.policy, views.images)
        self.policy.train()
        for step in range(steps):
            ticks = rng.choice(ticks_all, batch_size)
            picks = rng.integers(0, len(self.which), batch_size)
            target, weight = _targets(views, ticks, self.which, picks)
            out = self._forward(embedded, ticks, picks)
            loss = sum(_loss(out[:, i], target, weight) for i in range(out.shape[1]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            if on_step is not None:
                on_step(step + 1, float(loss.item()))
        self.policy.eval()

    @torch.no_grad()
    def score(self, views: CubeViews, batch: int = 64, seed: int = 1) -> Grounding:
        """Each held-out tick with a random instruction: is the predicted pick cube (top image,
        read from the last head) where the named cube is?"""
        rng = np.random.default_rng(seed)
        ticks_all = np.arange(0, len(views), len(CAMERAS))
        picks_all = rng.integers(0, len(self.which), len(ticks_all))
        size = views.images.shape[2]
        embedded = embed_images(self.policy, views.images)
        errs, nearest = [], []
        for i in range(0, len(ticks_all), batch):
            ticks, picks = ticks_all[i : i + batch], picks_all[i : i + batch]
            out = torch.sigmoid(self._forward(embedded, ticks, picks)[:, -1, 0, :2]).numpy() * size
            for n, (t, p) in enumerate(zip(ticks, picks, strict=True)):
                cube = self.which[p].pick
                if not views.visible[t, cube]:
                    continue
                d = np.linalg.norm(views.uv[t] - out[n], axis=-1)  # (C,) to every cube
                d = np.where(views.visible[t], d, np.inf)
                errs.append(d[cube])
                nearest.append(int(np.argmin(d)) == cube)
        e = np.asarray(errs)
        return Grounding(
            median_error_px=float(np.median(e)) if e.size else float("nan"),
            within_cube=float((e < 12).mean()) if e.size else float("nan"),
            closest_is_named=float(np.mean(nearest)) if nearest else float("nan"),
        )


__all__ = [
    "Grounder",
    "Grounding",
    "Instruction",
    "embed_images",
    "instructions",
    "prefix",
    "prefix_streams",
    "tokenize",
]
