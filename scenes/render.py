"""Offscreen camera rendering of the tabletop (MuJoCo + EGL), for policies, recording and the UI.

A `CameraRenderer` owns its own `MjData` and GL context: create and use it on one thread (never
the thread that paces the control loop), and feed it `qpos` vectors copied from snapshots.
Images are uint8 (H, W, 3) RGB.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from scenes import EGL_HINT


class RenderUnavailableError(RuntimeError):
    """Offscreen rendering is impossible on this machine; the message says what to install."""


class CameraRenderer:
    """Renders named cameras of a model from `qpos` vectors, at one fixed size [px]."""

    def __init__(self, model: mujoco.MjModel, width: int = 256, height: int = 256) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.width, self.height = width, height
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as e:  # GL errors arrive as several exception types
            gl = os.environ.get("MUJOCO_GL", "<unset>")
            raise RenderUnavailableError(EGL_HINT.format(gl=gl) + f" ({e})") from e

    def render(self, qpos: np.ndarray, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Images for each camera at the configuration `qpos` (nq,)."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        out = {}
        for cam in cameras:
            self._renderer.update_scene(self.data, camera=cam)
            out[cam] = self._renderer.render().copy()
        return out

    def close(self) -> None:
        self._renderer.close()
