"""`TeleopDriver`: a 6-DoF gizmo target turned into SO-100 joint targets by IK on the sim thread.

Any thread records the newest request (`set_target`, `jog`, `set_gripper`, `end_drag`,
`release`); only the sim thread reads the env and runs IK (`ArmIK` owns its own `MjData`). Each
control tick the IK is warm-started from the last commanded joints, and the step towards its
solution is limited to `max_joint_speed` so motion is smooth; the IK keeps the joints inside
their limits, so an unreachable target is approached as closely as the limits allow.

A target set by a drag is followed while the drag lasts; after `end_drag` (or a jog) it is
followed until the arm has arrived or stalls, then dropped: the arm holds where it got to.
`release` (a browser disconnect) drops the target at once and holds the measured pose. Positions
are [m] in the world frame, quaternions wxyz, joint targets SO-100 units (5 x [deg], gripper
[0..100]). Requests that are not finite are refused with `ValueError`; should the IK ever yield
a target that is not finite, the request is dropped and the arm holds its measured pose.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from scenes.env import TabletopEnv
from scenes.ik import ArmIK
from scenes.so100 import sim_to_so100, so100_limits
from scenes.tabletop import CONTROL_HZ, TCP_SITE


@dataclass(frozen=True)
class PoseRequest:
    """One gizmo target: TCP position (3,) [m] and orientation (4,) wxyz, world frame."""

    pos: np.ndarray  # (3,) [m]
    wxyz: np.ndarray  # (4,)
    seq: int  # increases with every request
    settle: bool  # True: drop once reached (drag ended, jog); False: follow (dragging)


@dataclass(frozen=True)
class TeleopStatus:
    """What the UI shows about teleop (a copy; written on the sim thread)."""

    following: bool  # a pose target is being followed
    pos_err: float  # [m] IK position error of the last solve (nan before the first)
    applied_seq: int  # the newest request seq the sim thread has used
    applied_tick: int  # `TeleopDriver.ticks_run` of the tick that first used `applied_seq`
    gripper: float  # [0..100] commanded gripper


class TeleopDriver:
    """`app.runtime.sim_thread.Driver` for the gizmo, the jog keys and the gripper buttons."""

    def __init__(
        self,
        model: mujoco.MjModel,
        max_joint_speed: float = 2.0,  # [rad/s] per joint
        ik_iters: int = 2,  # differential IK steps per control tick (the QP is the cost)
        orientation_cost: float = 0.05,  # orientation is a soft goal (5-DoF arm)
        arrive_tol: float = 2e-3,  # [m] a settling target is dropped within this error
    ) -> None:
        self.ik = ArmIK(model)
        self.max_step = max_joint_speed / CONTROL_HZ  # [rad] per control tick
        self.ik_iters = ik_iters
        self.orientation_cost = orientation_cost
        self.arrive_tol = arrive_tol
        self._limits = so100_limits()  # (6, 2) SO-100 units
        self._site = model.site(TCP_SITE).id
        self._lock = threading.Lock()
        self._req: PoseRequest | None = None
        self._seq = 0
        self._sync = True  # next tick: command := measured joints
        self._gripper: float | None = None  # [0..100]; None = keep the current one
        self._tcp_pos = np.zeros(3)  # (3,) [m] last TCP seen on the sim thread
        self._tcp_wxyz = np.array([1.0, 0.0, 0.0, 0.0])  # (4,)
        self._q_cmd: np.ndarray | None = None  # (6,) [rad] last commanded arm joints
        self._still_ticks = 0
        self._status = TeleopStatus(False, float("nan"), 0, -1, 0.0)
        self.ticks_run = 0  # control ticks this driver has started (sim thread)

    # ---- requests from any thread -------------------------------------------------------------
    def set_target(self, pos: np.ndarray, wxyz: np.ndarray, settle: bool = False) -> int:
        """Follow the TCP pose `pos` (3,) [m], `wxyz` (4,); returns the request's seq."""
        p = np.asarray(pos, dtype=np.float64).reshape(3)
        q = np.asarray(wxyz, dtype=np.float64).reshape(4)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 0):
            raise ValueError(f"a teleop target must be finite, got pos {p}, wxyz {q}")
        with self._lock:
            self._seq += 1
            self._req = PoseRequest(p.copy(), q / np.linalg.norm(q), self._seq, settle)
            return self._seq

    def end_drag(self) -> None:
        """The drag ended: keep going to its last pose, then hold there."""
        with self._lock:
            r = self._req
            if r is not None:
                self._req = PoseRequest(r.pos, r.wxyz, r.seq, settle=True)

    def jog(self, delta_pos: np.ndarray) -> None:
        """Move the TCP target by `delta_pos` (3,) [m] from the current target (or TCP)."""
        d = np.asarray(delta_pos, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"a jog must be finite, got {d}")
        with self._lock:
            base = self._req
            pos = (base.pos if base is not None else self._tcp_pos) + d
            wxyz = base.wxyz if base is not None else self._tcp_wxyz
        self.set_target(pos, wxyz, settle=True)

    def release(self) -> None:
        """Drop any target now and hold the measured pose (browser gone, take over, reset)."""
        with self._lock:
            self._req = None
            self._sync = True

    def hold(self) -> None:
        """Become active holding the measured pose (same as `release`)."""
        self.release()

    def set_gripper(self, value: float) -> None:
        """Gripper command [0 closed .. 100 open] (clipped; `ValueError` if not finite)."""
        v = float(value)
        if not np.isfinite(v):
            raise ValueError(f"a gripper command must be finite, got {v}")
        with self._lock:
            self._gripper = float(np.clip(v, 0.0, 100.0))

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The TCP position (3,) [m] and wxyz (4,) last seen by the sim thread."""
        with self._lock:
            return self._tcp_pos.copy(), self._tcp_wxyz.copy()

    def status(self) -> TeleopStatus:
        return self._status

    # ---- the sim thread -------------------------------------------------------------------------
    def next_target(self, env: TabletopEnv) -> np.ndarray | None:
        self.ticks_run += 1
        self._read_tcp(env)
        with self._lock:
            req, sync, gripper = self._req, self._sync, self._gripper
            self._sync = False
        if sync or self._q_cmd is None:
            self._q_cmd = env.joints_rad()
        if gripper is None:  # keep the gripper where it is commanded now
            gripper = float(env.target()[5])
            with self._lock:
                if self._gripper is None:
                    self._gripper = gripper
        q = self._q_cmd
        pos_err = self._status.pos_err
        applied_seq, applied_tick = self._status.applied_seq, self._status.applied_tick
        if req is not None:
            res = self.ik.solve(
                q,
                req.pos,
                req.wxyz,
                orientation_cost=self.orientation_cost,
                max_iters=self.ik_iters,
            )
            dq = res.q[:5] - q[:5]  # (5,) [rad]
            peak = float(np.max(np.abs(dq)))
            if peak > self.max_step:
                dq *= self.max_step / peak
            q = q.copy()
            q[:5] += dq
            pos_err = float(np.linalg.norm(env.tcp_pos() - req.pos))  # [m] measured
            if req.seq != applied_seq:
                applied_seq, applied_tick = req.seq, self.ticks_run
            self._still_ticks = self._still_ticks + 1 if peak < 1e-4 else 0
            arrived = peak <= self.max_step and res.pos_err < self.arrive_tol
            if req.settle and (arrived or self._still_ticks >= 5):
                with self._lock:
                    if self._req is req:  # no newer request arrived meanwhile
                        self._req = None
        self._q_cmd = q
        out = sim_to_so100(q)  # (6,) SO-100 units
        out[5] = gripper
        out = np.clip(out, self._limits[:, 0], self._limits[:, 1])
        if not np.all(np.isfinite(out)):  # never command NaN: drop the request, hold
            with self._lock:
                self._req = None
                self._sync = True
            self._q_cmd = None
            out = None
        with self._lock:
            following = self._req is not None
        self._status = TeleopStatus(following, pos_err, applied_seq, applied_tick, gripper)
        return out

    def on_reset(self, env: TabletopEnv) -> None:
        with self._lock:
            self._req = None
            self._sync = True
            self._gripper = None

    def _read_tcp(self, env: TabletopEnv) -> None:
        pos = env.data.site_xpos[self._site].copy()
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, env.data.site_xmat[self._site])
        with self._lock:
            self._tcp_pos, self._tcp_wxyz = pos, wxyz


__all__ = ["PoseRequest", "TeleopDriver", "TeleopStatus"]
