"""Typed messages between the robot side and a policy: `Observation` in, `ActionChunk` out.

Joint values are SO-100 units (5 x [deg], gripper [0..100], see `scenes.so100`); images are
uint8 (H, W, 3) RGB keyed by scene camera name (`top`, `wrist`); timesteps count control ticks
(30 Hz) since the episode started.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What the robot reports at one control tick."""

    timestep: int  # control ticks since the episode started
    state: np.ndarray  # (6,) measured joints, SO-100 units
    task: str  # the instruction in force
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (H, W, 3) uint8
    #: Privileged sim state for scripted policies: colour -> (7,) cube pose (pos [m] + wxyz).
    cubes: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class ActionChunk:
    """H absolute joint targets for timesteps start_timestep .. start_timestep + H - 1."""

    start_timestep: int
    actions: np.ndarray  # (H, 6) SO-100 units
    instruction: str  # the instruction it was made for
    timings: dict[str, float] = field(default_factory=dict)  # stage -> [s]
    done: bool = False  # the policy believes the task is complete

    def __post_init__(self) -> None:
        a = self.actions
        if a.ndim != 2 or a.shape[1] != 6:
            raise ValueError(f"an action chunk is (H, 6), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("the policy returned NaN or Inf actions")


class Policy(Protocol):
    """Anything that turns an observation into an action chunk."""

    name: str
    chunk_size: int  # H
    cameras: tuple[str, ...]  # the scene cameras it needs in `Observation.images`
    needs_cubes: bool  # it reads `Observation.cubes` (scripted policies)

    def infer(self, obs: Observation) -> ActionChunk: ...

    def reset(self) -> None: ...
