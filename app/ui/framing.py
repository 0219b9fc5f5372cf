"""Where the 3D view looks from: one framing of the workspace (the arm, the cubes, the bin and
the zones) for the live app, its "Reset view" button and the exported replays.

Positions [m] in the world frame (z up, the arm's base at the origin, the workspace at +x)."""

from __future__ import annotations

from typing import Final, Protocol

#: Camera position and target that fill most of a landscape canvas with the workspace.
WORKSPACE_EYE: Final = (0.46, -0.25, 0.30)  # [m] in front of the table, to the right, above
WORKSPACE_TARGET: Final = (0.16, 0.0, 0.07)  # [m] low on the arm, between bin and zones
UP: Final = (0.0, 0.0, 1.0)
NEAR: Final = 0.01  # [m]


class _Camera(Protocol):
    """What viser's `server.initial_camera` and a client's `camera` both have."""

    position: object
    look_at: object
    up: object
    near: float


def frame_workspace(camera: _Camera) -> None:
    """Point `camera` (viser's `initial_camera` or one client's camera) at the workspace."""
    camera.up = UP
    camera.near = NEAR
    camera.position = WORKSPACE_EYE
    camera.look_at = WORKSPACE_TARGET


__all__ = ["NEAR", "UP", "WORKSPACE_EYE", "WORKSPACE_TARGET", "frame_workspace"]
