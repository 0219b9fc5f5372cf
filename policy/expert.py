"""`ScriptedExpert`: a privileged pick-and-place policy planned with IK, replanned every chunk.

It reads the measured joints (`Observation.state`, SO-100 units), the cube poses
(`Observation.cubes`) and the instruction (`Observation.task`, parsed by
`policy.instructions`). Each `infer` infers the phase from the state alone (is the cube in the
gripper? is it already placed?), plans a few IK waypoints (above the cube, grasp, lift, above
the goal, release, retreat), interpolates them in joint space and returns the first
`chunk_size` ticks. Nothing of the plan is kept between calls, so a cube moved mid-task is
simply re-planned for. Lengths [m], angles [rad] unless named `_deg`, time in control ticks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Final

import mujoco
import numpy as np

from policy.instructions import parse_instruction
from policy.types import ActionChunk, Observation
from scenes.ik import ArmIK, fingers_down_quat
from scenes.so100 import sim_to_so100, so100_to_sim
from scenes.tabletop import (
    BIN_INNER_HALF,
    BIN_POS,
    BIN_WALL_HEIGHT,
    CONTROL_HZ,
    CUBE_HALF,
    ZONE_POS,
)
from scenes.tasks import PickPlace, Sort, Stack, Task

GRIP_OPEN: Final = 32.0  # SO-100 gripper value while approaching (about 4.5 cm between the jaws)
#: How far the open moving jaw reaches from the cube centre along the closing axis [m].
MOVING_JAW_REACH: Final = 0.035
GRIP_CLOSED: Final = 0.0  # commanded when grasping; the jaw stalls on the cube
ZONE_INWARD: Final = 0.015  # [m] release point offset from a zone centre towards the base
#: Cube centre in the TCP frame when grasped [m]: 2 mm off the fixed jaw's pad, pad height.
GRASP_IN_TCP: Final = np.array([-0.0065, -0.0050, 0.0])  # (3,)


@dataclass(frozen=True)
class ExpertConfig:
    """Motion parameters of the scripted expert."""

    approach_height: float = 0.06  # [m] above the cube centre before descending
    carry_height: float = 0.085  # [m] TCP height while carrying
    joint_speed: float = 1.6  # [rad/s] peak joint speed of a move
    min_move_ticks: int = 6
    close_ticks: int = 12  # ticks spent closing the jaws
    open_ticks: int = 8  # ticks spent opening them at the goal
    pos_tol: float = 0.004  # [m] accept an IK solution this close
    near_tol: float = 0.006  # [m] "already there"

    def __post_init__(self) -> None:
        if not 0 < self.approach_height < 0.2 or self.joint_speed <= 0:
            raise ValueError(f"bad expert config {self}")


class _Plan:
    """Joint-space waypoints, turned into ticks of absolute targets [rad]."""

    def __init__(self, q0: np.ndarray, speed: float, min_ticks: int) -> None:
        self.rows: list[np.ndarray] = []
        self.q = q0.copy()  # (6,) [rad]
        self.speed = speed
        self.min_ticks = min_ticks

    def move(self, q: np.ndarray, ticks: int | None = None) -> None:
        """Smooth (cosine) joint interpolation from the last waypoint to `q` (6,) [rad]."""
        dq = q - self.q
        peak = float(np.max(np.abs(dq[:5])))  # [rad]
        n = ticks or max(self.min_ticks, int(np.ceil(peak / self.speed * CONTROL_HZ)))
        s = (1 - np.cos(np.pi * np.arange(1, n + 1) / n)) / 2  # (n,)
        self.rows.extend(self.q + s[:, None] * dq[None, :])
        self.q = q.copy()

    def hold(self, ticks: int) -> None:
        self.rows.extend([self.q.copy()] * ticks)

    def ticks(self, n: int) -> np.ndarray:
        """The first `n` targets (n, 6) [rad]; the last one is held if the plan is shorter."""
        rows = self.rows[:n] or [self.q]
        rows = rows + [rows[-1]] * (n - len(rows))
        return np.array(rows)


class ScriptedExpert:
    """Pick-and-place by IK waypoints, replanned from the observed state every chunk."""

    name = "scripted"
    chunk_size = 50
    cameras: tuple[str, ...] = ()
    needs_cubes = True

    def __init__(self, model: mujoco.MjModel, config: ExpertConfig = ExpertConfig()) -> None:
        self.config = config
        self.ik = ArmIK(model)  # its own MjData, never the env's

    def reset(self) -> None:
        """Nothing to forget: the expert keeps no plan between chunks."""

    # ---- the policy interface ------------------------------------------------------------
    def infer(self, obs: Observation) -> ActionChunk:
        """A chunk of `chunk_size` absolute targets (SO-100 units) from `obs.timestep` on;
        `done` once the task is solved and the arm has backed off. Raises
        `InstructionError` for an instruction it cannot act on."""
        t0 = time.perf_counter()
        task = parse_instruction(obs.task).build()
        q = so100_to_sim(obs.state)  # (6,) [rad]
        plan, done = self._plan(task, q, obs.cubes)
        actions = sim_to_so100(plan.ticks(self.chunk_size))  # (H, 6)
        return ActionChunk(
            start_timestep=obs.timestep,
            actions=actions,
            instruction=obs.task,
            timings={"plan": time.perf_counter() - t0},
            done=done,
        )

    # ---- planning ----------------------------------------------------------------------------
    def _plan(self, task: Task, q: np.ndarray, cubes: dict[str, np.ndarray]) -> tuple[_Plan, bool]:
        cfg = self.config
        plan = _Plan(q, cfg.joint_speed, cfg.min_move_ticks)
        tcp, R = self.ik.forward(q)
        color = next((c for c in task.colors if not task.placed(c, cubes)), None)
        if color is None:  # done: open, back off upwards, hold
            q_open = self._with_grip(q, GRIP_OPEN)
            if tcp[2] < cfg.carry_height - 0.01:
                plan.move(q_open, cfg.open_ticks)
                self._move_to(plan, tcp + [0, 0, cfg.carry_height - tcp[2]], None)
            return plan, tcp[2] >= cfg.carry_height - 0.01
        cube = cubes[color]
        if self._holding(q, tcp, R, cube[:3]):
            self._place(plan, task, color, cube, tcp, R, cubes)
        else:
            others = tuple(p[:3] for c, p in cubes.items() if c != color)
            self._pick(plan, cube, tcp, others)
        return plan, False

    def _pick(
        self, plan: _Plan, cube: np.ndarray, tcp: np.ndarray, others: tuple[np.ndarray, ...]
    ) -> None:
        cfg = self.config
        yaw = self._grasp_yaw(cube[:3], _yaw(cube[3:]), others)
        quat = fingers_down_quat(yaw)
        x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        # TCP such that the cube centre lands at GRASP_IN_TCP: TCP = c - R @ g.
        grasp = cube[:3] - GRASP_IN_TCP[0] * x_axis - np.array([0, 0, GRASP_IN_TCP[1]])
        grasp[2] = max(grasp[2], CUBE_HALF - GRASP_IN_TCP[1])
        above = grasp + [0, 0, cfg.approach_height]
        q_now = plan.q
        at_grasp = np.linalg.norm(tcp - grasp) < cfg.near_tol
        over = np.linalg.norm(tcp[:2] - grasp[:2]) < cfg.near_tol and tcp[2] > grasp[2]
        if not at_grasp:
            if not over:
                if tcp[2] < above[2] - 0.02:  # get clear of the cubes first
                    lift = tcp + [0, 0, above[2] - tcp[2]]
                    self._move_to(plan, lift, None, grip=GRIP_OPEN)
                self._move_to(plan, above, quat, grip=GRIP_OPEN)
            elif plan.q[5] < so100_to_sim(np.r_[np.zeros(5), GRIP_OPEN - 5])[5]:
                plan.move(self._with_grip(q_now, GRIP_OPEN), cfg.open_ticks)
            self._descend(plan, grasp, quat)
        plan.move(self._with_grip(plan.q, GRIP_CLOSED), cfg.close_ticks)
        plan.hold(4)
        self._move_to(plan, grasp + [0, 0, cfg.carry_height - grasp[2]], quat)

    def _place(
        self,
        plan: _Plan,
        task: Task,
        color: str,
        cube: np.ndarray,
        tcp: np.ndarray,
        R: np.ndarray,
        cubes: dict[str, np.ndarray],
    ) -> None:
        cfg = self.config
        plan.q = self._with_grip(plan.q, GRIP_CLOSED)  # keep squeezing while carrying
        goal, goal_yaw = self._goal(task, color, cubes)
        # Keep the cube where it is in the hand: the cube offset in the TCP frame.
        off_tcp = R.T @ (cube[:3] - tcp)  # (3,)
        cube_yaw = _yaw(cube[3:])
        tcp_yaw = np.arctan2(R[1, 0], R[0, 0])
        rel = cube_yaw - tcp_yaw  # cube yaw in the hand
        want = goal_yaw - rel if goal_yaw is not None else tcp_yaw
        yaw = self._grasp_yaw(goal, want)
        quat = fingers_down_quat(yaw)
        R_goal = _rot_down(yaw)
        tcp_goal = goal - R_goal @ off_tcp
        carry = tcp_goal.copy()
        carry[2] = max(cfg.carry_height, tcp_goal[2] + 0.02)
        if tcp[2] < carry[2] - 0.015 and np.linalg.norm(tcp[:2] - carry[:2]) > cfg.near_tol:
            self._move_to(plan, tcp + [0, 0, carry[2] - tcp[2]], None)
        if np.linalg.norm(tcp[:2] - carry[:2]) > cfg.near_tol:
            self._move_to(plan, carry, quat)
        if carry[2] - tcp_goal[2] > 0.005:
            self._descend(plan, tcp_goal, quat)
        plan.move(self._with_grip(plan.q, GRIP_OPEN), cfg.open_ticks)
        plan.hold(4)
        self._move_to(plan, tcp_goal + [0, 0, 0.05], None)

    def _goal(
        self, task: Task, color: str, cubes: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, float | None]:
        """Where to release cube `color`: its centre [m], and the yaw to align it with [rad]."""
        if isinstance(task, PickPlace):
            return np.array([*BIN_POS, BIN_WALL_HEIGHT + CUBE_HALF + 0.02]), None
        if isinstance(task, Stack):
            b = cubes[task.bottom]
            return b[:3] + [0, 0, 2 * CUBE_HALF + 0.003], _yaw(b[3:])
        if isinstance(task, Sort):
            zone = np.asarray(ZONE_POS[color])
            # Aim a little inside the zone towards the base: the far zone is at the edge of
            # the fingers-down workspace.
            xy = zone - ZONE_INWARD * zone / np.linalg.norm(zone)
            return np.array([*xy, CUBE_HALF + 0.004]), 0.0
        raise TypeError(f"the scripted expert cannot do task {task.spec}")

    # ---- helpers -----------------------------------------------------------------------------
    def _holding(self, q: np.ndarray, tcp: np.ndarray, R: np.ndarray, cube_pos: np.ndarray) -> bool:
        """Jaws stalled on a cube that sits between them."""
        grip = sim_to_so100(q)[5]
        in_hand = np.linalg.norm(R.T @ (cube_pos - tcp) - GRASP_IN_TCP) < 0.015
        return bool(in_hand and 5.0 < grip < 30.0)

    def _grasp_yaw(
        self, pos: np.ndarray, cube_yaw: float, avoid: tuple[np.ndarray, ...] = ()
    ) -> float:
        """The jaw yaw [rad] in {cube_yaw + k pi/2}: close to the arm's natural yaw at `pos`,
        with the open moving jaw kept clear of the bin walls and of the points in `avoid`."""
        natural = np.arctan2(pos[1], pos[0]) + np.pi / 2
        best, best_cost = natural, np.inf
        for k in range(-3, 4):
            yaw = cube_yaw + k * np.pi / 2
            turn = abs(_wrap(yaw - natural))
            if turn > 0.75 * np.pi:  # beyond what the wrist roll does comfortably
                continue
            x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            jaw_tip = pos[:2] - MOVING_JAW_REACH * x_axis[:2]  # the open moving jaw
            cost = turn + 4.0 * _bin_wall_overlap(jaw_tip)
            for p in avoid:
                cost += 4.0 * max(0.0, 0.035 - float(np.linalg.norm(jaw_tip - p[:2]))) / 0.035
            if cost < best_cost:
                best, best_cost = yaw, cost
        return float(best)

    def _with_grip(self, q: np.ndarray, grip: float) -> np.ndarray:
        out = q.copy()
        out[5] = so100_to_sim(np.r_[np.zeros(5), grip])[5]
        return out

    def _solve(self, q0: np.ndarray, pos: np.ndarray, quat: np.ndarray | None) -> np.ndarray:
        """IK from `q0`; if that sticks (e.g. the wrist roll at its limit), from fresh seeds
        with the roll set for the wanted yaw, then with the wrist allowed to tilt."""
        tol = self.config.pos_tol
        r = self.ik.solve(q0, pos, quat, orientation_cost=0.5)
        if quat is None or (r.pos_err < tol and r.rot_err < 0.05):
            return r.q
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, quat)
        roll = _wrap(np.arctan2(R[3], R[0]) - np.arctan2(pos[1], pos[0]) - np.pi / 2)
        best = r
        seeds = (roll, -roll) if r.rot_err > 0.3 else ()  # the yaw is off: a stuck wrist roll
        for seed_roll in seeds:
            q_seed = q0.copy()
            q_seed[0] = np.arctan2(pos[1], pos[0])
            q_seed[4] = seed_roll
            r = self.ik.solve(q_seed, pos, quat, orientation_cost=0.5)
            if r.pos_err + 0.05 * r.rot_err < best.pos_err + 0.05 * best.rot_err:
                best = r
            if r.pos_err < tol and r.rot_err < 0.05:
                return r.q
        r = self.ik.solve(best.q, pos, quat, orientation_cost=0.05)  # let the wrist tilt
        return r.q if r.pos_err < best.pos_err else best.q

    def _move_to(
        self, plan: _Plan, pos: np.ndarray, quat: np.ndarray | None, grip: float | None = None
    ) -> None:
        q = self._solve(plan.q, np.asarray(pos, dtype=np.float64), quat)
        if grip is not None:
            q = self._with_grip(q, grip)
        plan.move(q)

    def _descend(self, plan: _Plan, pos: np.ndarray, quat: np.ndarray) -> None:
        """Straight down to `pos` through a midpoint (joint interpolation bows otherwise)."""
        tcp, _ = self.ik.forward(plan.q)
        mid = (tcp + pos) / 2
        self._move_to(plan, mid, quat)
        self._move_to(plan, pos, quat)


def _wrap(a: float) -> float:
    """Angle [rad] wrapped to [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _bin_wall_overlap(xy: np.ndarray) -> float:
    """1 when `xy` [m] lies on (or within 1.5 cm of) a bin wall, 0 well clear of them."""
    d = np.abs(np.asarray(xy) - np.asarray(BIN_POS))  # (2,)
    outer = BIN_INNER_HALF + 0.008 + 0.015
    if np.all(d < outer) and np.max(d) > BIN_INNER_HALF - 0.015:
        return 1.0
    return 0.0


def _yaw(quat: np.ndarray) -> float:
    """Yaw [rad] about world z of a wxyz quaternion."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _rot_down(yaw: float) -> np.ndarray:
    """(3, 3) rotation of `fingers_down_quat(yaw)`."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, fingers_down_quat(yaw))
    return R.reshape(3, 3)


__all__ = ["ExpertConfig", "ScriptedExpert"]
