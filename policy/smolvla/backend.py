"""SmolVLA behind the `policy.types.Policy` protocol, loaded through lerobot's own calls.

`SmolVLABackend.load(spec)` takes a local checkpoint (`OUT`, `OUT/checkpoints/last/
pretrained_model` or a `pretrained_model` dir) or a Hub id (`lerobot/smolvla_base`, online
only); `load_policy_spec` adds `tiny` (a tiny random SmolVLA built offline, for a classroom
without weights) and `scripted`. Loading vets the checkpoint first (`policy.smolvla.checkpoint`):
state [6], action [6], a mappable camera and normalization stats for state and action, else
`CheckpointMismatch`; a malformed directory gets `CheckpointError`.

Then `SmolVLAPolicy.from_pretrained` + `make_pre_post_processors(cfg, pretrained_path=...)`.
`infer` feeds state [SO-100 units], uint8 images of the mapped scene cameras (as float
(3, H, W) in [0, 1]) and the task to the stock pipeline and returns `n_action_steps` absolute
joint targets [SO-100 units], with timings [s]: `preprocess`, `vision` (the SigLIP encoder),
`model` (prefix + denoising, vision included), `postprocess`, `total`.

On CPU the backend serves stock lerobot at once and builds the fast path
(`policy.smolvla.fast.accelerate`, preset `fast` by default: bf16, oneDNN packed weights, fused
SigLIP, per-chunk expert cache; <= 1% rel. error vs stock fp32) on a background thread, then
switches to it (`policy.smolvla.fast.switch.FastSwitch`). `fast=None` keeps stock; `speed_status()`
says which path serves, in words for the UI. The fast copy holds the weights again in bf16 (about
1.8 GB more at full size, packed weights included).
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Final

import mujoco
import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.smolvla import SmolVLAPolicy
from lerobot.processor import PolicyProcessorPipeline

from policy.features import ACTION, CAMERAS, STATE
from policy.runtime.controller import AsyncConfig
from policy.smolvla.checkpoint import (
    CheckpointError,
    CheckpointMismatch,
    check_features,
    check_noise_scale,
    check_stats,
    is_hub_id,
    read_async_settings,
    read_config,
    read_noise_scale,
    resolve_checkpoint,
)
from policy.smolvla.fast.switch import FastSwitch
from policy.smolvla.offline import (
    BUILD_VERSION,
    DEFAULT_CACHE,
    build_random_pretrained,
    build_smolvlm_dir,
    built_size,
)
from policy.types import ActionChunk, Observation, Policy
from scenes.so100 import so100_limits

log = logging.getLogger(__name__)

NOISE_SEED: Final = 0  # of the flow-matching noise after each reset()

DEFAULT_FAST: Final = "fast"  # the fast-path preset a CPU backend switches to (None: stock)


def _pipeline_stats(pipeline: PolicyProcessorPipeline, step_name: str) -> dict[str, Any] | None:
    for step in pipeline.steps:
        if type(step).__name__ == step_name:
            return getattr(step, "stats", None)
    return None


def ensure_vlm_dir(name: str) -> None:
    """Rebuild a locally built SmolVLM dir a checkpoint points at, if it was deleted."""
    p = Path(name)
    if not p.is_absolute() or p.exists():
        return
    built = built_size(p)
    if built is None or built[1] != BUILD_VERSION:
        raise CheckpointError(f"the checkpoint's VLM directory {p} is missing")
    log.info("rebuilding the %s SmolVLM dir at %s", built[0], p)
    build_smolvlm_dir(built[0], p.parent)


def _resolve_spec(spec: str | Path) -> Path:
    """A local `pretrained_model` dir for a path or a Hub id (downloaded when online)."""
    text = str(spec)
    p = Path(text).expanduser()
    if not is_hub_id(text):
        return resolve_checkpoint(p)
    from huggingface_hub import snapshot_download

    try:
        local = snapshot_download(text)
    except Exception as e:  # offline, unknown repo, network: all mean "cannot get it"
        raise CheckpointError(
            f"cannot fetch {text!r} from the Hugging Face hub ({type(e).__name__}: {e}); "
            "offline, use 'tiny' or a local checkpoint dir"
        ) from e
    return resolve_checkpoint(local)


class SmolVLABackend:
    """A loaded SmolVLA checkpoint as a `Policy` (thread-safe: one inference at a time)."""

    needs_cubes = False

    def __init__(
        self,
        policy: SmolVLAPolicy,
        preprocessor: PolicyProcessorPipeline,
        postprocessor: PolicyProcessorPipeline,
        camera_keys: dict[str, str],
        name: str,
        *,
        fast: str | None = DEFAULT_FAST,
        async_settings: AsyncConfig | None = None,
        noise_scale: float = 1.0,
    ) -> None:
        """`camera_keys`: scene camera -> the checkpoint's image key it feeds. `fast`: a preset
        name of `policy.smolvla.fast.accelerate.PRESETS` to build in the background and switch to
        (CPU only), or None for stock lerobot; an unknown name raises ValueError listing them.
        `async_settings`: the threshold g and aggregate the checkpoint's card recommends.
        `noise_scale`: what the flow-matching noise each chunk starts from is multiplied by
        (1: lerobot's sampling; 0: every chunk integrates from the noise's mean, so the same
        observation always gives the same chunk); ValueError outside [0, 1]."""
        self.policy = policy
        self.async_settings = async_settings
        self.pre = preprocessor
        self.post = postprocessor
        self.camera_keys = dict(camera_keys)
        self.name = name
        self.cameras: tuple[str, ...] = tuple(camera_keys)
        cfg = policy.config
        self.chunk_size = int(min(cfg.n_action_steps, cfg.chunk_size))  # H
        self._limits = so100_limits()  # (6, 2) SO-100 units
        self._lock = threading.Lock()
        #: The flow-matching noise of every chunk, re-seeded by `reset()`: an episode's chunks
        #: do not depend on what ran before it in this process (eval is reproducible per seed).
        self._noise = torch.Generator().manual_seed(NOISE_SEED)
        self.noise_scale = check_noise_scale(noise_scale, "SmolVLABackend")
        self.noise_from_card = False  # True where `load` took the scale from the card
        self._vision_s = 0.0
        self._vision_t0 = 0.0
        self._timed_thread: int | None = None  # only infer()'s thread times the vision tower
        self.last_clipped_fraction = 0.0  # share of the last chunk's values clipped to limits
        vision = policy.model.vlm_with_expert.get_vlm_model().vision_model
        vision.register_forward_pre_hook(self._vision_start)  # also fire on the fast copy
        vision.register_forward_hook(self._vision_end)
        device = str(cfg.device or "cpu")
        self.fast = FastSwitch(policy, fast, self._warm_up_batch, self._lock, device=device)
        self.fast.start()

    def _vision_start(self, *_: Any) -> None:
        if threading.get_ident() == self._timed_thread:
            self._vision_t0 = time.perf_counter()

    def _vision_end(self, *_: Any) -> None:
        if threading.get_ident() == self._timed_thread:
            self._vision_s += time.perf_counter() - self._vision_t0

    def _warm_up_batch(self) -> dict[str, Any]:
        """A preprocessed batch of blank images and a zero state, shaped like `infer`'s."""
        raw: dict[str, Any] = {STATE: torch.zeros(6), "task": "warm up"}  # SO-100 units
        for key in self.camera_keys.values():
            shape = tuple(self.policy.config.input_features[key].shape)  # (3, H, W)
            raw[key] = torch.full(shape, 0.5)
        with torch.inference_mode():
            return self.pre(raw)

    def speed_status(self) -> str:
        """Which inference path serves, for the UI: "stock (by request)", "stock (fast path
        warming up: fast)", "fast (fast: bf16, patch matmul, SDPA, ...)", "stock (fast path
        failed: <reason>)" or "stock (the fast path is for CPU; ...)"."""
        return self.fast.status()

    # ---- loading ------------------------------------------------------------------------
    @classmethod
    def load(
        cls,
        spec: str | Path,
        *,
        scene_cameras: tuple[str, ...] = CAMERAS,
        device: str | None = None,
        name: str | None = None,
        fast: str | None = DEFAULT_FAST,
    ) -> SmolVLABackend:
        """Load a checkpoint path or Hub id; `CheckpointError` / `CheckpointMismatch` say why
        not. `device` defaults to cuda when available, else cpu. `fast`: see `__init__`."""
        ckpt = _resolve_spec(spec)
        cfg_dict = read_config(ckpt)
        camera_keys = check_features(cfg_dict, scene_cameras)
        async_settings = read_async_settings(ckpt)
        noise_scale = read_noise_scale(ckpt)
        for f in ("policy_preprocessor.json", "policy_postprocessor.json"):
            if not (ckpt / f).is_file():
                raise CheckpointError(
                    f"checkpoint {ckpt} lacks {f} (its normalization stats); re-save it with "
                    "lerobot >= 0.4 or finetune it on your dataset"
                )
        ensure_vlm_dir(str(cfg_dict.get("vlm_model_name", "")))
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        try:
            config = PreTrainedConfig.from_pretrained(ckpt)
        except Exception as e:  # draccus raises many types for a bad field
            raise CheckpointError(
                f"{ckpt}/config.json does not parse as a lerobot config: {e}"
            ) from e
        config.device = device
        policy = SmolVLAPolicy.from_pretrained(ckpt, config=config)
        policy.eval()
        pre, post = make_pre_post_processors(
            config,
            pretrained_path=str(ckpt),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        check_stats(_pipeline_stats(pre, "NormalizerProcessorStep"), f"{ckpt} (preprocessor)")
        post_stats = _pipeline_stats(post, "UnnormalizerProcessorStep")
        if post_stats is None or ACTION not in post_stats:
            raise CheckpointMismatch(f"{ckpt} (postprocessor) has no stats for '{ACTION}'")
        log.info("loaded %s on %s; cameras %s", ckpt, device, camera_keys)
        backend = cls(
            policy,
            pre,
            post,
            camera_keys,
            name or str(spec),
            fast=fast,
            async_settings=async_settings,
            noise_scale=1.0 if noise_scale is None else noise_scale,
        )
        backend.noise_from_card = noise_scale is not None
        return backend

    # ---- Policy protocol ----------------------------------------------------------------
    def infer(self, obs: Observation) -> ActionChunk:
        """One chunk of H absolute joint targets [SO-100 units] for `obs`."""
        t0 = time.perf_counter()
        missing = [c for c in self.cameras if c not in obs.images]
        if missing:
            raise ValueError(f"{self.name} needs camera images {missing}; got {list(obs.images)}")
        raw: dict[str, Any] = {
            STATE: torch.as_tensor(np.asarray(obs.state, np.float32)),  # (6,) SO-100 units
            "task": obs.task,
        }
        for cam, key in self.camera_keys.items():
            img = np.ascontiguousarray(obs.images[cam])  # (H, W, 3) uint8
            raw[key] = torch.from_numpy(img).permute(2, 0, 1).float() / 255.0  # (3, H, W)
        with self._lock, torch.inference_mode():
            self._vision_s = 0.0
            self._timed_thread = threading.get_ident()
            batch = self.pre(raw)
            t1 = time.perf_counter()
            runner = self.fast.policy  # stock until the fast path serves
            cfg = self.policy.config
            noise = self.noise_scale * torch.randn(
                1, cfg.chunk_size, cfg.max_action_dim, generator=self._noise
            ).to(cfg.device)  # (1, chunk_size, max_action_dim) fp32
            chunk = runner.predict_action_chunk(batch, noise=noise)  # (1, chunk_size, 6) normalized
            t2 = time.perf_counter()
            out = self.post(chunk)
            vision_s = self._vision_s
        actions = out[0, : self.chunk_size].cpu().numpy().astype(np.float64)  # (H, 6)
        clipped = np.clip(actions, self._limits[:, 0], self._limits[:, 1])
        self.last_clipped_fraction = float(np.mean(clipped != actions)) if actions.size else 0.0
        t3 = time.perf_counter()
        timings = {
            "preprocess": t1 - t0,
            "vision": vision_s,
            "model": t2 - t1,
            "postprocess": t3 - t2,
            "total": t3 - t0,
        }
        if not np.all(np.isfinite(actions)):
            return ActionChunk(obs.timestep, actions, obs.task, timings)  # raises: NaN/Inf
        return ActionChunk(obs.timestep, clipped, obs.task, timings)

    def reset(self) -> None:
        """Forget lerobot's internal queues and restart the noise sequence (call per episode)."""
        with self._lock:
            self.policy.reset()
            self.fast.reset()
            self._noise.manual_seed(NOISE_SEED)


def random_checkpoint(size: str, cache_dir: str | Path | None = None) -> Path:
    """A random-weight SmolVLA `pretrained_model` dir (neutral stats) of `size` "tiny" or
    "full" (SmolVLM2-500M shapes, about 1.7 GB), built once offline and cached."""
    base = Path(cache_dir or DEFAULT_CACHE)
    out = base / f"smolvla-{size}-random-v{BUILD_VERSION}"
    if not (out / "model.safetensors").is_file():
        log.info("building %s (once)", out)
        tmp = base / f"{out.name}.tmp{os.getpid()}"
        build_random_pretrained(tmp, size, cache_dir=base)
        if out.exists():  # another process finished first
            shutil.rmtree(tmp)
        else:
            tmp.rename(out)
    return out


def tiny_checkpoint(cache_dir: str | Path | None = None) -> Path:
    """The tiny random SmolVLA `pretrained_model` dir, built once offline."""
    return random_checkpoint("tiny", cache_dir)


def load_policy_spec(
    spec: str,
    model: mujoco.MjModel,
    *,
    cache_dir: str | Path | None = None,
    fast: str | None = DEFAULT_FAST,
) -> Policy:
    """`scripted`, `tiny`, `starter`, a checkpoint path or a Hub id -> a `Policy` for the scene
    `model`.

    The cameras the checkpoint needs must exist in `model`; errors name the problem. `fast`:
    the SmolVLA fast-path preset (see `SmolVLABackend`), None for stock.
    """
    if spec == "scripted":
        from policy.expert.scripted import ScriptedExpert

        return ScriptedExpert(model)
    cameras = tuple(
        c for c in CAMERAS if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) >= 0
    )
    if spec == "tiny":
        return SmolVLABackend.load(
            tiny_checkpoint(cache_dir), scene_cameras=cameras, name="tiny", fast=fast
        )
    if spec == "starter":
        from policy.smolvla.starter import starter_checkpoint

        return SmolVLABackend.load(
            starter_checkpoint(cache_dir), scene_cameras=cameras, name="starter", fast=fast
        )
    return SmolVLABackend.load(spec, scene_cameras=cameras, fast=fast)


__all__ = [
    "DEFAULT_FAST",
    "CheckpointError",
    "CheckpointMismatch",
    "SmolVLABackend",
    "ensure_vlm_dir",
    "load_policy_spec",
    "random_checkpoint",
    "tiny_checkpoint",
]
