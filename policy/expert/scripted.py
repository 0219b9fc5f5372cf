"""`ScriptedExpert`: a privileged pick-and-place policy planned with IK, replanned every chunk.

It reads the measured joints (`Observation.state`, SO-100 units), the cube poses
(`Observation.cubes`) and the instruction (`Observation.task`, parsed by
`policy.expert.instructions`). Each `infer` infers the phase from the state alone (is the cube in
the gripper, half grasped or half released? is it already placed?), plans a few IK waypoints
(above the cube, grasp, lift, above the goal, release, retreat), times them with
`policy.expert.trajectory.JointPath` and returns the first `chunk_size` ticks.

Nothing of the plan is kept between calls, so a cube moved mid-task is simply re-planned for.
Plans are built to be *consistent* under replanning, which asynchronous inference does every
few ticks: constant-speed joint lines without an ease-in (a replan from a later point of the
same move continues it at the same speed), decelerations that depend on the distance left, a
jaw that closes or opens from its measured value (a half-done grasp or release is resumed,
never undone), and holds that state-based phase tests make unnecessary once their purpose
(the jaw stalled on the cube, the cube let go) is visible in the state. Later picks are
planned with the cubes where they will be by then (a cube in the hand at its goal).
Under latency a replan still starts out of step with the actions executing meanwhile (planned
from an older state, whose holds and decelerations turned out differently), so `infer_after`
keeps those committed actions and continues the new plan from where they end.
Lengths [m], angles [rad] unless named `_deg`, time in control ticks.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from typing import Literal

import mujoco
import numpy as np

from policy.expert.grasp import (
    GRASP_APPROACH_IN_TCP,
    GRASP_IN_TCP,
    GRIP_CLOSED,
    GRIP_EMPTY_OPEN,
    GRIP_HELD,
    GRIP_OPEN,
    GRIP_SHUT,
    GRIP_STALL,
    JAW_UNITS_PER_TICK,
    KEEP_YAW,
    RELEASE_TOL,
    comfortable_yaw,
    cube_in_hand,
    grasp_yaw,
    in_bin,
    quat_yaw,
    release_goal,
    rot_down,
    wrap,
)
from policy.expert.instructions import parse_instruction
from policy.expert.trajectory import JointPath, PathTiming
from policy.types import ActionChunk, Observation
from scenes.ik import ArmIK, fingers_down_quat
from scenes.so100 import sim_to_so100, so100_to_sim
from scenes.tabletop import (
    CONTROL_HZ,
    CUBE_HALF,
)
from scenes.tasks import PickPlace, Task


@dataclass(frozen=True)
class ExpertConfig:
    """Motion parameters of the scripted expert."""

    approach_height: float = 0.06  # [m] above the cube centre before descending
    carry_height: float = 0.085  # [m] TCP height while carrying
    timing: PathTiming = PathTiming()  # joint and jaw speeds [rad/s]
    close_hold_ticks: int = 4  # ticks held after the jaw should have stalled on the cube
    open_hold_ticks: int = 1  # ticks held after the jaw should be open, for the cube to drop
    settle_ticks: int = 3  # ticks held at the release point before opening
    retreat_height: float = 0.05  # [m] TCP lift after a release
    pos_tol: float = 0.004  # [m] accept an IK solution this close
    near_tol: float = 0.006  # [m] "already there"
    #: [m] carrying a cube this close (xy) to above its goal, and above it: descend at once,
    #: correcting the offset on the way down, rather than first moving over the goal and
    #: stopping. A learned policy hovers a few mm off the goal; DAgger demos from there
    #: labelled "move over, stop, then descend" taught it to keep hovering (37 of 50 stack
    #: episodes; benchmarks/README.md, fifteenth session).
    descend_tol: float = 0.025
    #: Turn a cube to its stack partner's yaw (mod 90 deg) on the way, instead of carrying it
    #: with the wrist's yaw kept. Aligning asks for up to 45 deg of wrist roll either way, and
    #: the way flips where the two yaws differ by 45 deg: a learned policy, which barely sees a
    #: cube's yaw at 128 px, averaged the two and swung the wrist above the goal (of the
    #: fifteenth session's starter's 23 stack episodes held above the goal, 19 had a partner
    #: yawed 15-45 deg off the arm's natural yaw; two DAgger rounds without aligning took it
    #: from 20 to 28 of 50 stacks, none held above; benchmarks/README.md, sixteenth session).
    #: A stack succeeds at any relative yaw.
    align_stack_yaw: bool = False
    lift_clear_tol: float = 0.02  # [m] xy this far off the cube and low: lift before moving
    #: [rad] (6 joints) a plan passing this close to the last queued action continues it.
    continue_tol: float = 0.1
    #: [ticks] how far out of step with the queue a continuing plan may be found.
    continue_shift_ticks: int = 15
    carry_slack: float = 0.01  # [m] below `carry_height` by this counts as carried high enough
    ik_rot_tol: float = 0.05  # [rad] accept an IK orientation this close
    #: [m] cube centre along the TCP's closing axis where the open jaws are lowered
    #: (`GRASP_APPROACH_IN_TCP`; `GRASP_IN_TCP[0]` lowers it 2 mm off the fixed jaw's pad).
    grasp_approach_x: float = float(GRASP_APPROACH_IN_TCP[0])

    def __post_init__(self) -> None:
        if not 0 < self.approach_height < 0.2 or self.carry_height <= 0:
            raise ValueError(f"bad expert config {self}")
        if min(self.close_hold_ticks, self.open_hold_ticks) < 0:
            raise ValueError(f"hold ticks must be >= 0, got {self}")

    def at_speed(self, factor: float) -> ExpertConfig:
        """The same motions `factor` times as fast (0.5: half speed, episodes about twice as
        long): joint and jaw speeds scaled by `factor`, the deceleration time and the holds
        [ticks] by 1 / `factor`, so each move keeps its shape."""
        if not 0.1 <= factor <= 2.0:
            raise ValueError(f"expert speed factor must be in [0.1, 2], got {factor}")
        t = self.timing
        timing = replace(
            t,
            arm_speed=t.arm_speed * factor,
            jaw_speed=t.jaw_speed * factor,
            stop_time=t.stop_time / factor,
        )
        return replace(
            self,
            timing=timing,
            close_hold_ticks=round(self.close_hold_ticks / factor),
            open_hold_ticks=round(self.open_hold_ticks / factor),
            settle_ticks=round(self.settle_ticks / factor),
        )


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance [m] from point `p` to the segment from `a` to `b` (all (3,) [m])."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


class ScriptedExpert:
    """Pick-and-place by IK waypoints, replanned from the observed state every chunk."""

    name = "scripted"
    chunk_size = 50
    cameras: tuple[str, ...] = ()
    needs_cubes = True

    def __init__(self, model: mujoco.MjModel, config: ExpertConfig = ExpertConfig()) -> None:
        self.config = config
        self.ik = ArmIK(model)  # its own MjData, never the env's
        self._ik_lock = threading.Lock()  # `ik` has one MjData: one plan at a time

    def reset(self) -> None:
        """Nothing to forget: the expert keeps no plan between chunks."""

    # ---- the policy interface ------------------------------------------------------------
    def infer(self, obs: Observation) -> ActionChunk:
        """A chunk of `chunk_size` absolute targets (SO-100 units) from `obs.timestep` on;
        `done` once the task is solved and the arm has backed off. Raises
        `InstructionError` for an instruction it cannot act on."""
        t0 = time.perf_counter()
        path, done = self._plan_obs(obs, self.chunk_size)
        actions = sim_to_so100(path.ticks(self.chunk_size))  # (H, 6)
        return self._chunk(obs, actions, done, t0)

    def infer_after(self, obs: Observation, queued: np.ndarray) -> ActionChunk:
        """Like `infer`, but continuing `queued` (n, 6) SO-100 units: the actions the robot
        executes from `obs.timestep` on while this chunk is computed (`ContinuingPolicy`).

        The plan from `obs` is the freshest, but its timeline starts at the observation, and
        the arm will by then have executed the queue, planned from an older observation
        whose timing differed (a hold it turned out not to need, a deceleration a later
        replan skips). Merged by timestep, the two would be spliced out of phase, e.g. the jaw
        closing above the cube. So the chunk keeps the queued actions and continues the plan
        from its point nearest the last of them, within `continue_shift_ticks` of the plan's
        own timing; when none is near (the world changed: a cube moved, a grasp failed), the
        plan replaces the queue.
        """
        t0 = time.perf_counter()
        cfg = self.config
        h, n = self.chunk_size, len(queued)
        if not 0 < n < h:
            return self.infer(obs)
        path, done = self._plan_obs(obs, n + h)
        rows = path.ticks(n + 2 * h)  # (n + 2H, 6) [rad]
        last = so100_to_sim(np.asarray(queued[-1], dtype=np.float64))  # (6,) [rad]
        lo, hi = max(0, n - 1 - cfg.continue_shift_ticks), n + cfg.continue_shift_ticks
        dist = np.full(n + h, np.inf)  # (n + H,) [rad]
        dist[lo:hi] = np.linalg.norm(rows[lo:hi] - last, axis=1)
        # Of equally near points (a hold) the one nearest the plan's own timing: a plan that
        # agrees with the queue is not shifted, and repeated requests never stretch a hold.
        ties = np.flatnonzero(dist <= dist.min() + 1e-6)
        j = int(ties[np.argmin(np.abs(ties - (n - 1)))])
        if dist[j] > cfg.continue_tol:
            return self._chunk(obs, sim_to_so100(rows[:h]), done, t0)
        actions = np.concatenate([queued, sim_to_so100(rows[j + 1 : j + 1 + h - n])])  # (H, 6)
        return self._chunk(obs, actions, done, t0)

    def _chunk(self, obs: Observation, actions: np.ndarray, done: bool, t0: float) -> ActionChunk:
        return ActionChunk(
            start_timestep=obs.timestep,
            actions=actions,
            instruction=obs.task,
            timings={"plan": time.perf_counter() - t0},
            done=done,
        )

    def _plan_obs(self, obs: Observation, horizon: int) -> tuple[JointPath, bool]:
        """The plan from `obs`, at least `horizon` ticks long (or to the end of the task)."""
        task = parse_instruction(obs.task).build()
        with self._ik_lock:
            return self._plan(task, so100_to_sim(obs.state), obs.cubes, horizon)

    # ---- planning: which phase the state is in -----------------------------------------------
    def _plan(
        self, task: Task, q: np.ndarray, cubes: dict[str, np.ndarray], horizon: int
    ) -> tuple[JointPath, bool]:
        """The path from joints `q` [rad] through the task's remaining cubes, planned until it
        is longer than `horizon` [ticks]; and whether the task is done."""
        cfg = self.config
        path = JointPath(q, cfg.timing)
        tcp, R = self.ik.forward(q)
        grip = float(sim_to_so100(q)[5])
        color = next((c for c in task.colors if not task.placed(c, cubes)), None)
        if color is None:  # done: open, back off upwards, hold
            self._back_off(path, tcp)
            return path, tcp[2] >= cfg.carry_height - cfg.carry_slack
        cube = cubes[color]
        in_hand = cube_in_hand(tcp, R, cube[:3]) and GRIP_SHUT < grip < GRIP_EMPTY_OPEN
        goal, goal_yaw = release_goal(task, color, cubes, cfg.align_stack_yaw)
        pending = [c for c in task.colors if c != color and not task.placed(c, cubes)]
        retreat = not pending  # else the next pick lifts straight up out of the release
        if in_hand and grip >= GRIP_HELD and np.linalg.norm(cube[:3] - goal) < RELEASE_TOL:
            self._release(path, tcp, retreat)  # half open at the goal: keep opening
        elif in_hand and grip < GRIP_HELD:
            self._place(path, goal, goal_yaw, cube, tcp, R, retreat)
        elif isinstance(task, PickPlace) and in_bin(cube[:2]):
            self._back_off(path, tcp)  # let go above the bin: wait while it drops in
            return path, False
        else:
            self._pick_and_place(path, task, color, cubes, retreat, horizon)
        # Plan on through the cubes still to do, so that the chunk (and a chunk computed
        # while this one executes) never runs out into a hold that a replan would not repeat.
        # Each later pick sees the cubes where they will be by then (the ones before it at
        # their goals), not where they are now: the grasp yaw avoids its neighbours, and a
        # cube still in the hand must not count as one, or a replan after its release would
        # choose another yaw and disagree with the chunk already queued.
        future = {**cubes, color: np.r_[goal, cube[3:]]}  # colour -> (7,)
        for i, c in enumerate(pending):
            self._pick_and_place(path, task, c, future, i == len(pending) - 1, horizon)
            future[c] = np.r_[release_goal(task, c, future)[0], future[c][3:]]
        if not covers(path, horizon):
            tcp, _ = self.ik.forward(path.q)
            self._back_off(path, tcp)
        return path, False

    def _pick_and_place(
        self,
        path: JointPath,
        task: Task,
        color: str,
        cubes: dict[str, np.ndarray],
        retreat: bool,
        horizon: int,
    ) -> None:
        """Pick cube `color` from where the path ends, then place it, predicting the grasp
        (`retreat`: rise after the release), until the path outlasts `horizon` [ticks]."""
        if covers(path, horizon):
            return
        cube = cubes[color]
        tcp, _ = self.ik.forward(path.q)
        others = tuple(p[:3] for c, p in cubes.items() if c != color)
        self._pick(path, cube, tcp, others)
        if covers(path, horizon):
            return
        tcp, R = self.ik.forward(path.q)
        in_hand = np.r_[tcp + R @ GRASP_IN_TCP, cube[3:]]  # (7,) where the grasp holds it
        goal, goal_yaw = release_goal(task, color, cubes, self.config.align_stack_yaw)
        self._place(path, goal, goal_yaw, in_hand, tcp, R, retreat)

    # ---- planning: the phases ----------------------------------------------------------------
    def _jaw(self, path: JointPath, grip: float, grip_now: float, extra_ticks: int) -> None:
        """Step the jaw target to `grip` and hold the arm while the jaw gets from the measured
        `grip_now` to where it stops (`GRIP_STALL` on a cube when closing), plus `extra_ticks`.
        Anchored to the measured jaw, a replan mid-way resumes rather than restarts it."""
        stop = max(grip, GRIP_STALL) if grip < grip_now else grip - 2.0
        ticks = int(np.ceil(max(0.0, abs(grip_now - stop)) / JAW_UNITS_PER_TICK))
        path.q = self._with_grip(path.q, grip)
        path.hold(ticks + extra_ticks)

    def _open(self, path: JointPath) -> None:
        """Open the jaws from their measured value and wait until they are open."""
        grip_now = float(sim_to_so100(path.q)[5])
        if grip_now < GRIP_OPEN - 2.0:
            self._jaw(path, GRIP_OPEN, grip_now, self.config.open_hold_ticks)

    def _back_off(self, path: JointPath, tcp: np.ndarray) -> None:
        """Open the jaws (from where they are) and rise to the carry height."""
        cfg = self.config
        if tcp[2] < cfg.carry_height - cfg.carry_slack:
            self._open(path)
            self._move_to(path, tcp + [0, 0, cfg.carry_height - tcp[2]], None)

    def _release(self, path: JointPath, tcp: np.ndarray, retreat: bool) -> None:
        """Open the jaws from their measured value, let the cube drop free, then (`retreat`)
        rise. Without the retreat the path ends at the release point, where a replan after
        the release starts too (a retreat that stops would be a deceleration it skips)."""
        self._open(path)
        if retreat:
            self._move_to(path, tcp + [0, 0, self.config.retreat_height], None)

    def _pick(
        self, path: JointPath, cube: np.ndarray, tcp: np.ndarray, others: tuple[np.ndarray, ...]
    ) -> None:
        """Above the cube, straight down, close (from the measured jaw). The lift is
        `_place`'s, the same one a replan with the cube in the hand makes."""
        cfg = self.config
        yaw = grasp_yaw(cube[:3], quat_yaw(cube[3:]), others)
        quat = fingers_down_quat(yaw)
        x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        # TCP such that the cube centre lands at (x, GRASP_IN_TCP[1]): TCP = c - R @ g. The
        # jaws are lowered with the cube centred (`grasp_approach_x`); closing slides it to
        # the fixed jaw's pad (`GRASP_IN_TCP`), so a grasp under way may see the cube anywhere
        # between the two.
        lowered = np.array([0, 0, GRASP_IN_TCP[1]])
        grasp = cube[:3] - cfg.grasp_approach_x * x_axis - lowered
        held = cube[:3] - GRASP_IN_TCP[0] * x_axis - lowered
        grasp[2] = held[2] = max(grasp[2], CUBE_HALF - GRASP_IN_TCP[1])
        if not self._reachable(path.q, grasp, quat):  # e.g. at the edge of the workspace
            grasp = held
        above = grasp + [0, 0, cfg.approach_height]
        at_grasp = _segment_distance(tcp, grasp, held) < cfg.near_tol
        xy_off = float(np.linalg.norm(tcp[:2] - grasp[:2]))
        over = xy_off < cfg.near_tol and tcp[2] > grasp[2]
        grip = float(sim_to_so100(path.q)[5])
        closing = at_grasp and GRIP_SHUT <= grip < GRIP_OPEN - 1.0  # a grasp under way
        if not closing:
            if grip < GRIP_OPEN - 5:  # closed on nothing (or carried empty): open first
                self._open(path)
            if not at_grasp:
                if not over:
                    if tcp[2] < above[2] - 0.02 and xy_off > cfg.lift_clear_tol:
                        lift = tcp + [0, 0, above[2] - tcp[2]]  # get clear of the cubes first
                        self._move_to(path, lift, None, grip=GRIP_OPEN, stop=False)
                    self._move_to(path, above, quat, grip=GRIP_OPEN)
                self._descend(path, grasp, quat, above[2], GRIP_OPEN)
            grip = GRIP_OPEN
        self._jaw(path, GRIP_CLOSED, grip, cfg.close_hold_ticks)

    def _place(
        self,
        path: JointPath,
        goal: np.ndarray,
        goal_yaw: float | Literal["keep"] | None,
        cube: np.ndarray,
        tcp: np.ndarray,
        R: np.ndarray,
        retreat: bool,
    ) -> None:
        """Lift and carry the cube (squeezing) above `goal`, down, open, (`retreat`) rise.
        `goal_yaw` [rad]: turn the cube to it (mod 90 deg); None: any jaw yaw near the arm's
        natural one; KEEP_YAW: the wrist's yaw as it is, where that is comfortable."""
        cfg = self.config
        path.q = self._with_grip(path.q, GRIP_CLOSED)  # keep squeezing while carrying
        # Keep the cube where it is in the hand: the cube offset in the TCP frame.
        off_tcp = R.T @ (cube[:3] - tcp)  # (3,)
        cube_yaw = quat_yaw(cube[3:])
        tcp_yaw = np.arctan2(R[1, 0], R[0, 0])
        rel = cube_yaw - tcp_yaw  # cube yaw in the hand
        if goal_yaw == KEEP_YAW and comfortable_yaw(goal, tcp_yaw):
            yaw = tcp_yaw
        elif isinstance(goal_yaw, float):
            yaw = grasp_yaw(goal, goal_yaw - rel)
        else:
            yaw = grasp_yaw(goal, tcp_yaw)
        quat = fingers_down_quat(yaw)
        R_goal = rot_down(yaw)
        tcp_goal = goal - R_goal @ off_tcp
        carry = tcp_goal.copy()
        carry[2] = max(cfg.carry_height, tcp_goal[2] + 0.02)
        off = float(np.linalg.norm(tcp[:2] - carry[:2]))
        descend_now = off <= cfg.descend_tol and tcp[2] > tcp_goal[2]
        far = off > cfg.near_tol and not descend_now
        if tcp[2] < carry[2] - 0.015 and far:
            self._move_to(path, tcp + [0, 0, carry[2] - tcp[2]], None, stop=False)
        if far:
            self._move_to(path, carry, quat)
        # Release only once the TCP is where IK can take it (IK may stop short of tcp_goal).
        arrived = False
        if np.linalg.norm(tcp - tcp_goal) < 0.015:
            reach, _ = self.ik.forward(self._solve(path.q, tcp_goal, quat))
            arrived = bool(np.linalg.norm(tcp - reach) < cfg.pos_tol)
        if not arrived:
            self._descend(path, tcp_goal, quat, carry[2], None)
            path.hold(cfg.settle_ticks)
        path.q = self._with_grip(path.q, GRIP_STALL)  # open from where the jaw stalled
        self._release(path, tcp_goal, retreat)

    # ---- helpers -----------------------------------------------------------------------------
    def _with_grip(self, q: np.ndarray, grip: float) -> np.ndarray:
        out = q.copy()
        out[5] = so100_to_sim(np.r_[np.zeros(5), grip])[5]
        return out

    def _reachable(self, q0: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> bool:
        """IK from `q0` reaches the TCP position `pos` [m] within `pos_tol`."""
        tcp, _ = self.ik.forward(self._solve(q0, pos, quat))
        return bool(np.linalg.norm(tcp - pos) < self.config.pos_tol)

    def _solve(self, q0: np.ndarray, pos: np.ndarray, quat: np.ndarray | None) -> np.ndarray:
        """IK from `q0`; if that sticks (e.g. the wrist roll at its limit), from fresh seeds
        with the roll set for the wanted yaw, then with the wrist allowed to tilt."""
        tol = self.config.pos_tol
        r = self.ik.solve(q0, pos, quat, orientation_cost=0.5)
        if quat is None or (r.pos_err < tol and r.rot_err < self.config.ik_rot_tol):
            return r.q
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, quat)
        roll = wrap(np.arctan2(R[3], R[0]) - np.arctan2(pos[1], pos[0]) - np.pi / 2)
        best = r
        seeds = (roll, -roll) if r.rot_err > 0.3 else ()  # the yaw is off: a stuck wrist roll
        for seed_roll in seeds:
            q_seed = q0.copy()
            q_seed[0] = np.arctan2(pos[1], pos[0])
            q_seed[4] = seed_roll
            r = self.ik.solve(q_seed, pos, quat, orientation_cost=0.5)
            if r.pos_err + 0.05 * r.rot_err < best.pos_err + 0.05 * best.rot_err:
                best = r
            if r.pos_err < tol and r.rot_err < self.config.ik_rot_tol:
                return r.q
        r = self.ik.solve(best.q, pos, quat, orientation_cost=0.05)  # let the wrist tilt
        return r.q if r.pos_err < best.pos_err else best.q

    def _move_to(
        self,
        path: JointPath,
        pos: np.ndarray,
        quat: np.ndarray | None,
        grip: float | None = None,
        stop: bool = True,
    ) -> None:
        q = self._solve(path.q, np.asarray(pos, dtype=np.float64), quat)
        if grip is not None:
            q = self._with_grip(q, grip)
        path.move(q, stop=stop)

    def _descend(
        self,
        path: JointPath,
        pos: np.ndarray,
        quat: np.ndarray,
        top_z: float,
        grip: float | None,
    ) -> None:
        """Straight down to `pos` from `top_z` [m], through a midpoint (joint interpolation
        bows otherwise) that is dropped once the TCP is below it."""
        tcp, _ = self.ik.forward(path.q)
        mid = np.array([pos[0], pos[1], (top_z + pos[2]) / 2])
        if tcp[2] > mid[2] + 0.005:
            self._move_to(path, mid, quat, grip=grip, stop=False)
        self._move_to(path, pos, quat, grip=grip)


def covers(path: JointPath, horizon: int) -> bool:
    """The path outlasts `horizon` [ticks]: planning further would not change the chunk."""
    return path.duration_s * CONTROL_HZ > horizon


__all__ = ["ExpertConfig", "ScriptedExpert"]
