"""Differential inverse kinematics for the SO-100 arm (mink + daqp).

`ArmIK` owns its own `mink.Configuration` (and so its own `MjData`) built from the scene model:
it never reads or writes the env's data. Only the five body joints move; the jaw and every
other degree of freedom (the cubes' free joints) are frozen by an equality constraint, and the
joint limits are hard QP inequalities, so an unreachable target is approached as closely as the
limits allow. Angles are [rad], lengths [m], quaternions wxyz, frames named `T_world_target`.
"""

from __future__ import annotations

from typing import NamedTuple

import mink
import mujoco
import numpy as np

from scenes.tabletop import ARM_JOINTS, TCP_SITE


class IKResult(NamedTuple):
    """The outcome of one `ArmIK.solve`."""

    q: np.ndarray  # (6,) [rad] arm joints in `scenes.so100.JOINT_NAMES` order (jaw = q_init's)
    pos_err: float  # [m] remaining TCP position error
    rot_err: float  # [rad] remaining orientation error (0 when no orientation was asked for)
    iterations: int


def fingers_down_quat(yaw: float) -> np.ndarray:
    """TCP orientation (4,) wxyz: fingers pointing down, the jaws closing along world
    `(cos(yaw), sin(yaw), 0)` [rad]. `yaw = pi/2` is the closing axis of an arm facing +x."""
    c, s = np.cos(yaw), np.sin(yaw)
    R_world_tcp = np.array([[c, 0.0, s], [s, 0.0, -c], [0.0, 1.0, 0.0]])  # (3, 3)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, R_world_tcp.ravel())
    return quat


def closing_axis(R_world_tcp: np.ndarray) -> np.ndarray:
    """The world direction (3,) along which the jaws close: the TCP frame's x axis."""
    return np.asarray(R_world_tcp)[:, 0].copy()


class ArmIK:
    """Damped, limit-respecting differential IK that drives the TCP site to a target pose."""

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str = TCP_SITE,
        lm_damping: float = 1e-3,
        posture_cost: float = 1e-3,
        limit_margin: float = 0.02,
        max_step: float = 0.35,
    ) -> None:
        """`lm_damping`: Levenberg-Marquardt damping of the frame task (larger = smaller steps
        far from the target); `posture_cost`: pull towards `q_init` [1/rad], resolving
        redundancy with the least motion; `limit_margin` [rad]: kept away from the limits;
        `max_step` [rad]: the largest joint change per iteration (avoids Newton overshoot)."""
        self.model = model
        self.site = site
        self.max_step = max_step
        self.rot_weight = 0.05  # [m/rad] how errors are traded when ranking iterates
        self.configuration = mink.Configuration(model)  # owns its own MjData
        self._qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])  # (6,)
        arm_dofs = {int(model.joint(j).dofadr[0]) for j in ARM_JOINTS[:5]}
        frozen = [i for i in range(model.nv) if i not in arm_dofs]
        self._freeze = mink.DofFreezingTask(model, dof_indices=frozen)
        self._frame = mink.FrameTask(
            frame_name=site,
            frame_type="site",
            position_cost=1.0,
            orientation_cost=0.0,
            lm_damping=lm_damping,
        )
        self._posture = mink.PostureTask(model, cost=posture_cost)
        self._limits = [mink.ConfigurationLimit(model, min_distance_from_limits=limit_margin)]
        self._site_id = model.site(site).id
        lo, hi = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS]].T  # (6,), (6,)
        self._lo, self._hi = lo + 1.01 * limit_margin, hi - 1.01 * limit_margin

    def forward(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) [m] and rotation (3, 3) for arm joints `q_rad` (6,) [rad]."""
        self._set_q(q_rad, clip=False)
        d = self.configuration.data
        return d.site_xpos[self._site_id].copy(), d.site_xmat[self._site_id].reshape(3, 3).copy()

    def solve(
        self,
        q_init_rad: np.ndarray,
        pos: np.ndarray,
        quat: np.ndarray | None = None,
        *,
        orientation_cost: float = 0.5,
        max_iters: int = 60,
        pos_tol: float = 5e-4,
        rot_tol: float = 1e-2,
    ) -> IKResult:
        """Joint angles that put the TCP at `pos` (3,) [m] and, if given, orientation `quat`
        (4,) wxyz in the world frame, starting from `q_init_rad` (6,) [rad].

        Orientation is a soft goal weighted by `orientation_cost` relative to position (1.0),
        so a 5-DoF arm favours position when both cannot hold. Stops when the errors are below
        `pos_tol` [m] / `rot_tol` [rad], when a step no longer helps, or after `max_iters`.
        """
        q_init = np.asarray(q_init_rad, dtype=np.float64)
        pos = np.asarray(pos, dtype=np.float64)
        if q_init.shape != (6,) or pos.shape != (3,):
            raise ValueError(f"q_init is (6,) and pos (3,), got {q_init.shape}, {pos.shape}")
        self._set_q(q_init)
        cfg = self.configuration
        self._posture.set_target(cfg.q)
        if quat is None:
            self._frame.set_orientation_cost(0.0)
            wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        else:
            self._frame.set_orientation_cost(orientation_cost)
            wxyz = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
        T_world_target = mink.SE3.from_rotation_and_translation(mink.SO3(wxyz), pos)
        self._frame.set_target(T_world_target)

        with_rot = quat is not None
        pos_err, rot_err = self._errors(T_world_target, with_rot)
        best = (pos_err + self.rot_weight * rot_err, cfg.q.copy(), pos_err, rot_err)
        it, since_best = 0, 0
        while it < max_iters and not (pos_err < pos_tol and rot_err < rot_tol):
            it += 1
            v = mink.solve_ik(
                cfg,
                [self._frame, self._posture],
                dt=1.0,
                solver="daqp",
                limits=self._limits,
                constraints=[self._freeze],
            )  # (nv,) [rad] joint step (dt = 1)
            peak = np.max(np.abs(v))
            if peak > self.max_step:  # a shorter step stays inside the (convex) limits
                v *= self.max_step / peak
            cfg.integrate_inplace(v, 1.0)
            pos_err, rot_err = self._errors(T_world_target, with_rot)
            score = pos_err + self.rot_weight * rot_err
            if score < best[0] - 1e-7:
                best, since_best = (score, cfg.q.copy(), pos_err, rot_err), 0
            else:
                since_best += 1
                if since_best >= 4:  # converged as far as the limits allow
                    break
        _, q_best, pos_err, rot_err = best
        cfg.update(q_best)
        q = cfg.q[self._qadr].copy()
        q[5] = q_init[5]
        return IKResult(q=q, pos_err=float(pos_err), rot_err=float(rot_err), iterations=it)

    # ---- internals ---------------------------------------------------------------------------
    def _set_q(self, q_rad: np.ndarray, clip: bool = True) -> None:
        """Load arm joints (6,) [rad], by default clipped inside the limit margin so the QP is
        feasible; the jaw (which does not move the TCP) sits mid-range."""
        q_full = self.configuration.q.copy()
        q = np.clip(q_rad, self._lo, self._hi) if clip else np.array(q_rad, dtype=np.float64)
        q[5] = 0.5 * (self._lo[5] + self._hi[5])
        q_full[self._qadr] = q
        self.configuration.update(q_full)

    def _errors(self, T_world_target: mink.SE3, with_rot: bool) -> tuple[float, float]:
        T_world_tcp = self.configuration.get_transform_frame_to_world(self.site, "site")
        pos_err = float(np.linalg.norm(T_world_tcp.translation() - T_world_target.translation()))
        if not with_rot:
            return pos_err, 0.0
        R_target_tcp = T_world_target.rotation().inverse() @ T_world_tcp.rotation()
        rot_err = float(np.linalg.norm(R_target_tcp.log()))
        return pos_err, rot_err


__all__ = ["ArmIK", "IKResult", "closing_axis", "fingers_down_quat"]
