"""Observations from sim snapshots, with camera images rendered off the control thread.

`observation(snap, task)` is cheap (copies only) and safe on the sim thread. A policy that needs
cameras gets them from `SnapshotCameras`, a `policy.runtime.workers.Prepare` hook: the worker
renders the request's `SimSnapshot` (its `context`) on its own thread, with its own GL context.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from policy.features import IMAGE_SIZE
from policy.types import Observation
from scenes.env import SimSnapshot

log = logging.getLogger(__name__)


def observation(
    snap: SimSnapshot, task: str, images: dict[str, np.ndarray] | None = None
) -> Observation:
    """The `Observation` of one snapshot: joints, cubes, timestep = its control tick."""
    return Observation(
        timestep=snap.tick,
        state=snap.joints,
        task=task,
        images=images or {},
        cubes=snap.cubes,
    )


class SnapshotCameras:
    """Prepare hook: fill `obs.images` for `cameras` from the request's `SimSnapshot`.

    The `CameraRenderer` is created on first use, so on the thread that calls the hook (the
    worker's); use one instance per worker. `size` is the image edge [px]. `on_images`, if
    given, also gets every rendered set (camera -> image), on the worker thread: the UI shows
    the policy's own view instead of rendering the same scene again.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: tuple[str, ...],
        size: int = IMAGE_SIZE,
        on_images: Callable[[dict[str, np.ndarray]], None] | None = None,
    ) -> None:
        self.model = model
        self.cameras = cameras
        self.size = size
        self.on_images = on_images
        self._renderer: Any = None

    def __call__(self, obs: Observation, context: Any) -> Observation:
        if not self.cameras:
            return obs
        if not isinstance(context, SimSnapshot):
            raise TypeError(f"SnapshotCameras needs the request's SimSnapshot, got {context!r}")
        if self._renderer is None:
            from scenes.render import CameraRenderer  # needs an OpenGL context

            self._renderer = CameraRenderer(self.model, self.size, self.size)
        images = self._renderer.render(context.qpos, self.cameras)
        if self.on_images is not None:
            try:
                self.on_images(images)
            except Exception:  # showing the view failed (UI): the policy still gets its images
                log.exception("the policy's camera view was not shown")
        return Observation(obs.timestep, obs.state, obs.task, images, obs.cubes)

    def close(self) -> None:
        """Free the GL context (call on the thread that rendered, or at exit)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
