"""Where a world point appears in a camera image: the pinhole projection of a MuJoCo camera.

Used to label rendered frames for training a vision encoder: where each cube is in the top and
wrist views, and at what angle a world direction (a cube's edge) appears there. Positions are
metres in the world frame; pixel coordinates are (u, v) = (column, row) [px] with (0, 0) the
top-left corner of the image `CameraRenderer` returns, (width, height) its bottom-right.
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


def image_angle(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    points: np.ndarray,
    directions: np.ndarray,
    width: int,
    height: int,
    step: float = 0.01,
) -> np.ndarray:
    """The angle (N,) [rad] in the image of `camera` at which world `directions` (N, 3) through
    `points` (N, 3) [m] appear: atan2(dv, du) of the projected segment from each point to
    `step` [m] along its direction (u right, v down, so angles grow clockwise on screen). A
    cube's edge at 30 deg reads 30 deg in a camera looking straight down with x to the right.
    NaN where the segment is shorter than 0.5 px (the direction points along the view ray)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a, _ = project(model, data, camera, pts, width, height)
    b, _ = project(model, data, camera, pts + step * d, width, height)
    du, dv = (b - a).T
    angle = np.arctan2(dv, du)
    return np.where(np.hypot(du, dv) >= 0.5, angle, np.nan)


__all__ = ["image_angle", "project"]
