"""`SimSO100`: our MuJoCo tabletop as a lerobot `Robot`, so lerobot's own tools can drive it.

lerobot's `RobotClient` (async inference) builds its robot from a `RobotConfig`; this module
registers `SimSO100Config` as robot type `sim_so100`. lerobot's factory looks a custom
robot class up as `<config's package>.<class name lowercased>`, hence this module's name:
`SimSO100Config` in `policy.bridge.simso100` -> `policy.bridge.simso100.SimSO100`.

The robot speaks SO-100 units under lerobot's feature names (`shoulder_pan.pos` ... 5 x [deg],
`gripper.pos` [0..100]), like a calibrated `so100_follower`. Actions are absolute joint targets.

Time: the physics follows the wall clock. Every `get_observation` / `send_action` first steps
`TabletopEnv` by the control ticks (1 / `CONTROL_HZ` s each) that passed since the last call,
holding the last target, so the arm keeps moving (or holding) while the client waits. Both
calls must come from one thread (lerobot's control loop makes both), which owns the `MjData`.

Cameras: rendering costs about 0.25 s per frame pair on a CPU without a GPU, which would make
the robot, not the client, the bottleneck. So each camera is rendered once at `connect` and
that frame is served on every observation, as a real camera's `async_read` returns its latest
frame at once: the bytes on the wire are real, their content does not change.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from lerobot.robots import Robot, RobotConfig

from scenes.env import SimUnstableError, TabletopEnv
from scenes.so100 import FEATURE_NAMES, sim_to_so100, so100_to_sim
from scenes.tabletop import CAMERAS, CONTROL_HZ

log = logging.getLogger(__name__)

MAX_CATCH_UP_TICKS = 30  # a call after a longer pause steps at most this many ticks (1 s)


@RobotConfig.register_subclass("sim_so100")
@dataclass(kw_only=True)
class SimSO100Config(RobotConfig):
    """The simulated SO-100 on the tabletop; `image_size` [px], `seed` places the cubes."""

    cameras: tuple[str, ...] = CAMERAS
    image_size: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        # RobotConfig's check expects camera configs; ours are scene camera names.
        unknown = sorted(set(self.cameras) - set(CAMERAS))
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; the scene has {list(CAMERAS)}")
        if self.image_size <= 0:
            raise ValueError(f"image_size must be positive [px], got {self.image_size}")


class SimSO100(Robot):
    """lerobot `Robot` backed by `TabletopEnv`, stepped in wall-clock control ticks."""

    config_class = SimSO100Config
    name = "sim_so100"

    def __init__(self, config: SimSO100Config) -> None:
        super().__init__(config)
        self.config = config
        self.clock: Callable[[], float] = time.perf_counter  # [s]; tests may replace it
        self.env: TabletopEnv | None = None
        self.unstable_resets = 0  # times the physics blew up and the env reset itself
        self._frames: dict[str, np.ndarray] = {}  # camera -> (H, W, 3) uint8
        self._t0 = 0.0  # [s] clock at connect
        self._target: np.ndarray | None = None  # (6,) SO-100 units; None holds the home pose
        self._lock = threading.Lock()

    # ---- features (valid connected or not) --------------------------------------------
    @property
    def observation_features(self) -> dict:
        size = self.config.image_size
        cams = {cam: (size, size, 3) for cam in self.config.cameras}
        return {name: float for name in FEATURE_NAMES} | cams

    @property
    def action_features(self) -> dict:
        return {name: float for name in FEATURE_NAMES}

    # ---- lifecycle -----------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        if self.env is not None:
            raise RuntimeError(f"{self} is already connected")
        env = TabletopEnv()
        env.reset(self.config.seed)
        if self.config.cameras:
            from scenes.render import CameraRenderer  # needs an OpenGL context

            size = self.config.image_size
            renderer = CameraRenderer(env.model, size, size)
            try:
                self._frames = renderer.render(env.data.qpos.copy(), self.config.cameras)
            finally:
                renderer.close()
        self.env = env
        self._target = None
        self._t0 = self.clock()

    def disconnect(self) -> None:
        self.env = None

    # ---- I/O -------------------------------------------------------------------------------
    def get_observation(self) -> dict:
        with self._lock:
            env = self._advance()
            joints = env.joints()  # (6,) SO-100 units
        obs: dict = {name: float(v) for name, v in zip(FEATURE_NAMES, joints, strict=True)}
        return obs | self._frames

    def send_action(self, action: dict) -> dict:
        missing = [name for name in FEATURE_NAMES if name not in action]
        if missing:
            raise KeyError(f"action lacks {missing}; a SimSO100 action has {list(FEATURE_NAMES)}")
        target = np.array([float(action[name]) for name in FEATURE_NAMES])  # (6,) SO-100
        sent = sim_to_so100(so100_to_sim(target))  # what the joint limits let through
        with self._lock:
            self._advance()
            self._target = sent  # applied from the next control tick on, then held
        return {name: float(v) for name, v in zip(FEATURE_NAMES, sent, strict=True)}

    def _advance(self) -> TabletopEnv:
        """Step the physics up to the wall clock (holding the current target)."""
        env = self.env
        if env is None:
            raise ConnectionError(f"{self} is not connected; call connect() first")
        due = int((self.clock() - self._t0) * CONTROL_HZ)  # ticks since connect
        behind = due - env.tick
        if behind > MAX_CATCH_UP_TICKS:  # a long pause: skip the time rather than replay it
            self._t0 += (behind - MAX_CATCH_UP_TICKS) / CONTROL_HZ
            behind = MAX_CATCH_UP_TICKS
        for _ in range(max(0, behind)):
            try:
                env.step(self._target)
            except SimUnstableError as e:  # the env has reset itself; say so and go on
                self.unstable_resets += 1
                log.warning("%s: %s", self, e)
        return env


__all__ = ["SimSO100", "SimSO100Config"]
