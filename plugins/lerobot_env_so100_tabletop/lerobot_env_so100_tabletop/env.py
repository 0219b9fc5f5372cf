"""`SO100TabletopEnv`: the playground's tabletop as a gymnasium env, in lerobot's conventions.

A thin wrapper: `scenes.env.TabletopEnv` owns the physics, `scenes.tasks` the layouts and the
success predicate, `scenes.render.CameraRenderer` the images. One `step` is one 30 Hz control
tick. Units are the dataset writer's (`policy.features`):

- action (6,) float32: absolute joint targets in SO-100 units (5 x [deg], gripper [0..100]),
  clipped to the joint limits like our SmolVLA backend clips them;
- observation ``{"agent_pos": (6,) float32, "pixels": {"top": (H, W, 3) uint8, "wrist": ...}}``:
  the measured joints in SO-100 units and RGB camera images; lerobot's
  `preprocess_observation` turns them into ``observation.state`` and
  ``observation.images.top`` / ``.wrist`` (float (3, H, W) in [0, 1]);
- ``task_description``: the instruction (lerobot's rollout passes it as ``task``); ``task``:
  the task spec, e.g. ``pick_place(red)``.

`reset(seed=s)` places the cubes exactly as ``smolvla-playground eval`` does for episode seed
``s`` (`app.runtime.rollout.run_episode`: ``env.reset(s)``, then
``task.initialize_episode(env, default_rng(s))``). The episode terminates when the task
succeeds (``info["is_success"]``, reward 1) and truncates at the task's time limit, both
judged after the step, as our eval does.

Rendering is the cost (software EGL: about 15 frames/s per 256 px camera), physics is cheap.
Cameras are rendered every `image_stride` ticks and held in between: 1 (the default) is right
for every policy; a chunking policy that reads images only when its queue is empty (SmolVLA's
`select_action`, every `n_action_steps` ticks from the episode start) sees the same images
with `image_stride = n_action_steps` at 1 / n of the cost. `cameras=()` renders nothing: the
observation is ``{"agent_pos": ...}`` alone, for a policy that reads no image (the scripted
expert), at physics speed. `render()` (lerobot's eval videos) gives the top camera of this
tick, reusing the observation's image when it is fresh.

`torch_seed`: re-seed torch's global generator on every `reset()` (off by default: a side
effect on the whole process; see `SO100TabletopEnvConfig.torch_seed`).
"""

from __future__ import annotations

import math
from typing import Any, Final

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from policy.features import CAMERAS, FPS, IMAGE_SIZE
from scenes.env import SimUnstableError, TabletopEnv
from scenes.so100 import so100_limits
from scenes.tabletop import SceneOptions
from scenes.tasks import Task, TaskSpec

#: Slack of the state space beyond the joint limits [deg]: MuJoCo's joint limits are soft.
STATE_SLACK_DEG: Final = 10.0
VIDEO_CAMERA: Final = "top"


def episode_ticks(task: Task) -> int:
    """Control ticks of one episode at the task's time limit, as our eval counts them."""
    return math.ceil(task.time_limit_s * FPS - 1e-9)


class SO100TabletopEnv(gym.Env[dict[str, Any], np.ndarray]):
    """The SO-100 tabletop, one step per control tick (1 / 30 s of sim time)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str = "pick_place",
        instruction: str | None = None,
        episode_length: int | None = None,
        image_size: int = IMAGE_SIZE,
        image_stride: int = 1,
        cameras: tuple[str, ...] = CAMERAS,
        torch_seed: int | None = None,
        render_mode: str | None = "rgb_array",
    ) -> None:
        """`task`: a spec as our CLI takes it (``pick_place(green)``; `TaskError` lists the
        valid ones). `instruction`: the text given to the policy (default: the task's own).
        `episode_length` [control ticks]: default the task's time limit. `image_size` [px]:
        square camera images. `image_stride` [control ticks]: render the cameras every N
        ticks (see the module docstring). `cameras`: those observed, of `CAMERAS` (top,
        wrist); () for none. `torch_seed`: `torch.manual_seed` with it on every reset."""
        super().__init__()
        self._task: Task = TaskSpec.parse(task).build()
        self.task: str = str(self._task.spec)  # defaults filled in: pick_place(red)
        self.task_description: str = instruction or self._task.default_instruction
        self._max_episode_steps: int = episode_length or episode_ticks(self._task)
        if self._max_episode_steps < 1:
            raise ValueError(f"episode_length must be >= 1 control tick, got {episode_length}")
        if image_stride < 1:
            raise ValueError(f"image_stride must be >= 1 control tick, got {image_stride}")
        options = SceneOptions()
        if not 16 <= image_size <= options.offscreen_size:
            raise ValueError(
                f"image_size must be 16..{options.offscreen_size} px, got {image_size}"
            )
        cameras = tuple(cameras)
        if any(c not in CAMERAS for c in cameras) or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct names of {list(CAMERAS)}, got {cameras}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.image_size = image_size
        self.image_stride = image_stride
        self.cameras: tuple[str, ...] = cameras  # of the dataset writer's: top, wrist
        self.torch_seed = torch_seed
        self.sim = TabletopEnv(options)
        self._renderer: Any = None  # scenes.render.CameraRenderer, made on first render
        self._images: dict[str, np.ndarray] = {}  # camera -> (H, W, 3) uint8, held
        self._images_tick = -1  # control tick `_images` were rendered at

        lim = so100_limits().astype(np.float32)  # (6, 2) SO-100 units
        self.action_space = spaces.Box(lim[:, 0], lim[:, 1], dtype=np.float32)
        slack = np.array([STATE_SLACK_DEG] * 5 + [0.0], np.float32)  # gripper is clipped
        obs_spaces: dict[str, spaces.Space[Any]] = {
            "agent_pos": spaces.Box(lim[:, 0] - slack, lim[:, 1] + slack, dtype=np.float32),
        }
        if cameras:
            pixels = {
                c: spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8) for c in cameras
            }
            obs_spaces["pixels"] = spaces.Dict(pixels)
        self.observation_space = spaces.Dict(obs_spaces)

    # ---- gymnasium API --------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Our eval's layout for episode seed `seed`; without one, a seed drawn from the
        env's generator (itself seeded by the last `seed` given). With `torch_seed`, torch's
        global generator restarts from it (the policy's noise, drawn after this reset)."""
        super().reset(seed=seed)
        if self.torch_seed is not None:
            import torch  # only here: the env itself needs no torch

            torch.manual_seed(self.torch_seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        self.sim.reset(episode_seed)
        self._task.initialize_episode(self.sim, np.random.default_rng(episode_seed))
        self._images_tick = -1
        return self._observation(), {"seed": episode_seed, "is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """One control tick towards `action` (6,) SO-100 units; NaN/Inf raise ValueError."""
        target = np.asarray(action, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(target)):
            raise ValueError(f"action must be 6 finite SO-100 values, got {action!r}")
        target = np.clip(target, self.action_space.low, self.action_space.high)
        info: dict[str, Any] = {"is_success": False}
        try:
            self.sim.step(target)
        except SimUnstableError as e:  # the sim reset itself: end the episode as a failure
            info["error"] = str(e)
            return self._observation(), 0.0, False, True, info
        success = self._task.success(self.sim)
        info["is_success"] = success
        truncated = not success and self.sim.tick >= self._max_episode_steps
        return self._observation(), float(success), success, truncated, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The top camera now, (H, W, 3) uint8 (None without a render mode)."""
        if self.render_mode is None:
            return None
        if self._images_tick == self.sim.tick and VIDEO_CAMERA in self._images:
            return self._images[VIDEO_CAMERA].copy()
        return self._render((VIDEO_CAMERA,))[VIDEO_CAMERA]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- internals ------------------------------------------------------------------------
    def _render(self, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
        if self._renderer is None:
            from scenes.render import CameraRenderer  # needs an OpenGL context (EGL)

            self._renderer = CameraRenderer(self.sim.model, self.image_size, self.image_size)
        return self._renderer.render(self.sim.data.qpos, cameras)

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {"agent_pos": self.sim.joints().astype(np.float32)}  # (6,)
        if not self.cameras:
            return obs
        tick = self.sim.tick
        if self._images_tick < 0 or tick % self.image_stride == 0:
            self._images = self._render(self.cameras)
            self._images_tick = tick
        obs["pixels"] = {c: img.copy() for c, img in self._images.items()}
        return obs


__all__ = ["SO100TabletopEnv", "episode_ticks"]
