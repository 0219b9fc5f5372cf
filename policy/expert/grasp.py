"""What the scripted expert plans with besides IK: the jaw's measured values in SO-100 units
(gripper 0 closed .. 100 open), the grasp offset, and tabletop geometry helpers. Lengths [m],
angles [rad]."""

from __future__ import annotations

from typing import Final, Literal

import mujoco
import numpy as np

from scenes.ik import fingers_down_quat
from scenes.tabletop import BIN_INNER_HALF, BIN_POS, BIN_WALL_HEIGHT, CUBE_HALF, ZONE_POS
from scenes.tasks import PickPlace, Sort, Stack, Task, Zone

GRIP_OPEN: Final = 32.0  # SO-100 gripper value while approaching (about 4.5 cm between the jaws)
#: How far the open moving jaw reaches from the cube centre along the closing axis [m].
MOVING_JAW_REACH: Final = 0.035
GRIP_CLOSED: Final = 0.0  # commanded when grasping; the jaw stalls on the cube
GRIP_STALL: Final = 18.3  # measured gripper value with the jaw stalled on a 2.5 cm cube
#: Measured below this (and above `GRIP_SHUT`) the jaw has closed on the cube; between this and
#: `GRIP_EMPTY_OPEN` it is half closed or half open.
GRIP_HELD: Final = 21.5
#: How fast the jaw servo moves after a step of its target (measured: 32 -> 18 in 3 ticks).
JAW_UNITS_PER_TICK: Final = 6.0
GRIP_EMPTY_OPEN: Final = 30.0  # measured above this, the jaws hold nothing
GRIP_SHUT: Final = 5.0  # measured below this, the jaws closed on nothing
ZONE_INWARD: Final = 0.015  # [m] release point offset from a zone centre towards the base
#: Cube centre in the TCP frame when grasped [m]: 2 mm off the fixed jaw's pad, pad height.
GRASP_IN_TCP: Final = np.array([-0.0065, -0.0050, 0.0])  # (3,)
#: Cube centre in the TCP frame when the open jaws are lowered around it [m]: 5.5 mm from the
#: fixed jaw's pad, so a TCP up to ~5 mm off towards the fixed jaw (~12 mm towards the moving
#: one) still closes on it; closing slides the cube to `GRASP_IN_TCP`. Lowered at `GRASP_IN_TCP`
#: instead, a TCP 2 mm off lands the fixed jaw on the cube. (Centred in the 4.3 cm opening,
#: -13.5 mm, some descents near the workspace edge stop short.)
GRASP_APPROACH_IN_TCP: Final = np.array([-0.0100, -0.0050, 0.0])  # (3,)
RELEASE_TOL: Final = 0.015  # [m] a cube this close to its goal, in a half-open hand, is let go
IN_HAND_TOL: Final = 0.015  # [m] cube centre this close to the grasp point: it is in the hand
JAW_CLEARANCE: Final = 0.035  # [m] the open moving jaw wants this much room from other cubes
BIN_DROP_HEIGHT: Final = 0.02  # [m] release height of a cube above the bin's walls
STACK_GAP: Final = 0.003  # [m] release gap above the bottom cube
ZONE_DROP_GAP: Final = 0.004  # [m] release gap above a sorting zone
MAX_WRIST_TURN: Final = 0.75 * np.pi  # [rad] wrist roll off centre the arm does comfortably
KEEP_YAW: Final = "keep"  # `release_goal`'s yaw rule: carry with the wrist's yaw as it is


def wrap(a: float) -> float:
    """Angle [rad] wrapped to [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def bin_wall_overlap(xy: np.ndarray) -> float:
    """1 when `xy` [m] lies on (or within 1.5 cm of) a bin wall, 0 well clear of them."""
    d = np.abs(np.asarray(xy) - np.asarray(BIN_POS))  # (2,)
    outer = BIN_INNER_HALF + 0.008 + 0.015
    if np.all(d < outer) and np.max(d) > BIN_INNER_HALF - 0.015:
        return 1.0
    return 0.0


def in_bin(xy: np.ndarray) -> bool:
    """`xy` [m] lies within the bin's walls."""
    return bool(np.all(np.abs(np.asarray(xy) - np.asarray(BIN_POS)) < BIN_INNER_HALF))


def quat_yaw(quat: np.ndarray) -> float:
    """Yaw [rad] about world z of a wxyz quaternion."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rot_down(yaw: float) -> np.ndarray:
    """(3, 3) rotation of `fingers_down_quat(yaw)`."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, fingers_down_quat(yaw))
    return R.reshape(3, 3)


def cube_in_hand(tcp: np.ndarray, R: np.ndarray, cube_pos: np.ndarray) -> bool:
    """The cube sits between the jaws, where a grasp puts it."""
    return bool(np.linalg.norm(R.T @ (cube_pos - tcp) - GRASP_IN_TCP) < IN_HAND_TOL)


def natural_yaw(pos: np.ndarray) -> float:
    """The jaw yaw [rad] of the arm reaching fingers-down to `pos` [m] with its wrist roll
    centred: across the line from the base."""
    return float(np.arctan2(pos[1], pos[0]) + np.pi / 2)


def comfortable_yaw(pos: np.ndarray, yaw: float) -> bool:
    """The wrist roll reaches jaw yaw `yaw` [rad] at `pos` [m] comfortably."""
    return abs(wrap(yaw - natural_yaw(pos))) <= MAX_WRIST_TURN


def grasp_yaw(pos: np.ndarray, cube_yaw: float, avoid: tuple[np.ndarray, ...] = ()) -> float:
    """The jaw yaw [rad] in {cube_yaw + k pi/2}: close to the arm's natural yaw at `pos`,
    with the open moving jaw kept clear of the bin walls and of the points in `avoid`."""
    natural = natural_yaw(pos)
    best, best_cost = natural, np.inf
    for k in range(-3, 4):
        yaw = cube_yaw + k * np.pi / 2
        turn = abs(wrap(yaw - natural))
        if not comfortable_yaw(pos, yaw):
            continue
        x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        jaw_tip = pos[:2] - MOVING_JAW_REACH * x_axis[:2]  # the open moving jaw
        cost = turn + 4.0 * bin_wall_overlap(jaw_tip)
        for p in avoid:
            gap = float(np.linalg.norm(jaw_tip - p[:2]))  # [m]
            cost += 4.0 * max(0.0, JAW_CLEARANCE - gap) / JAW_CLEARANCE
        if cost < best_cost:
            best, best_cost = yaw, cost
    return float(best)


def release_goal(
    task: Task, color: str, cubes: dict[str, np.ndarray], align_stack_yaw: bool = False
) -> tuple[np.ndarray, float | Literal["keep"] | None]:
    """Where to release cube `color`: its centre [m], and its yaw rule: the yaw to align it
    with [rad], None (any jaw yaw near the arm's natural one) or KEEP_YAW (the wrist's yaw as
    it is; a stack unless `align_stack_yaw`, which turns it to the bottom cube's)."""
    if isinstance(task, PickPlace):
        return np.array([*BIN_POS, BIN_WALL_HEIGHT + CUBE_HALF + BIN_DROP_HEIGHT]), None
    if isinstance(task, Stack):
        b = cubes[task.bottom]
        yaw = quat_yaw(b[3:]) if align_stack_yaw else KEEP_YAW
        return b[:3] + [0, 0, 2 * CUBE_HALF + STACK_GAP], yaw
    if isinstance(task, Sort | Zone):
        zone = np.asarray(ZONE_POS[color])
        # Aim a little inside the zone towards the base: the far zone is at the edge of
        # the fingers-down workspace.
        xy = zone - ZONE_INWARD * zone / np.linalg.norm(zone)
        return np.array([*xy, CUBE_HALF + ZONE_DROP_GAP]), 0.0
    raise TypeError(f"the scripted expert cannot do task {task.spec}")


__all__ = [
    "grasp_yaw",
    "cube_in_hand",
    "KEEP_YAW",
    "release_goal",
    "GRIP_OPEN",
    "MOVING_JAW_REACH",
    "GRIP_CLOSED",
    "GRIP_STALL",
    "GRIP_HELD",
    "JAW_UNITS_PER_TICK",
    "GRIP_EMPTY_OPEN",
    "GRIP_SHUT",
    "ZONE_INWARD",
    "GRASP_IN_TCP",
    "GRASP_APPROACH_IN_TCP",
    "RELEASE_TOL",
    "IN_HAND_TOL",
    "JAW_CLEARANCE",
    "BIN_DROP_HEIGHT",
    "STACK_GAP",
    "ZONE_DROP_GAP",
    "wrap",
    "bin_wall_overlap",
    "in_bin",
    "quat_yaw",
    "rot_down",
]
