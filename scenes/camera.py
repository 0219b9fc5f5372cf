"""Where a world point appears in a camera image: the pinhole projection of a MuJoCo camera.

Used to label rendered frames (e.g. where each cube is in the top and wrist views) for
training a vision encoder. Positions are metres in the world frame; pixel coordinates are
(u, v) = (column, row) [px] with (0, 0) the top-left corner of the image `CameraRenderer`
returns, (width, height) its bottom-right.
"""

from __future__ import annotations

import mujoco
import numpy as np


def project(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    points: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) [px] of world `points` (N, 3) [m] in `camera`, and a mask (N,)
    of the points in front of the camera and inside the image. `data` must have its
    kinematics computed (`mj_kinematics` or `mj_forward`) for the pose to project from."""
    cam = model.camera(camera).id
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    rot = data.cam_xmat[cam].reshape(3, 3)  # columns: the camera's x (right), y (up), z (back)
    local = (pts - data.cam_xpos[cam]) @ rot  # (N, 3) in the camera frame
    depth = -local[:, 2]  # [m] along the viewing direction
    focal = 0.5 * height / np.tan(0.5 * np.deg2rad(model.cam_fovy[cam]))  # [px]
    safe = np.where(depth > 1e-6, depth, 1.0)
    u = 0.5 * width + focal * local[:, 0] / safe
    v = 0.5 * height - focal * local[:, 1] / safe
    uv = np.stack([u, v], axis=1)
    inside = (depth > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return uv, inside


__all__ = ["project"]
