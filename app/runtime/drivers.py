"""Drivers that decide the arm target on the sim thread (see `app.runtime.sim_thread.Driver`).

`JointTargetDriver`: targets set from any thread (joint sliders, gripper buttons), in SO-100
units (5 x [deg], gripper [0..100]); the sim thread reads the newest one each tick. A target
that is not 6 finite numbers is refused (`ValueError`, the previous one stays): `np.clip` keeps
NaN, so the check comes before the clip.
"""

from __future__ import annotations

import threading

import numpy as np

from scenes.env import TabletopEnv
from scenes.so100 import so100_limits


class JointTargetDriver:
    """Holds one joint target; `set` replaces it atomically (latest wins)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._target: np.ndarray | None = None  # (6,) SO-100 units
        self._limits = so100_limits()  # (6, 2)

    def set(self, target: np.ndarray) -> None:
        """Replace the target (6,) SO-100 units, clipped to the joint limits."""
        t = np.asarray(target, dtype=np.float64)
        if t.shape != (6,) or not np.all(np.isfinite(t)):
            raise ValueError(f"a joint target must be 6 finite SO-100 values, got {t!r}")
        t = np.clip(t, self._limits[:, 0], self._limits[:, 1])
        with self._lock:
            self._target = t

    def set_joint(self, index: int, value: float, current: np.ndarray) -> None:
        """Change one joint (SO-100 units), starting from `current` if nothing is set yet."""
        if not 0 <= index < 6:
            raise ValueError(f"joint index {index} is not one of 0..5")
        with self._lock:
            base = self._target if self._target is not None else np.asarray(current, float)
        t = base.copy()
        t[index] = float(value)
        self.set(t)

    def get(self) -> np.ndarray | None:
        with self._lock:
            return None if self._target is None else self._target.copy()

    def next_target(self, env: TabletopEnv) -> np.ndarray | None:
        with self._lock:
            return self._target

    def on_reset(self, env: TabletopEnv) -> None:
        with self._lock:
            self._target = None
