"""`TabletopEnv`: the one object that steps the SO-100 tabletop physics.

Whoever owns an env owns its `MjData` (the app's sim thread, or a headless eval loop). The env
advances in control ticks of `1 / CONTROL_HZ` s, each `PHYSICS_SUBSTEPS` physics steps, holding
the arm's position targets. Time is sim time [s]; joint quantities crossing this API are in
SO-100 units (see `scenes.so100`). Others read immutable `SimSnapshot`s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from scenes.so100 import sim_to_so100, so100_to_sim
from scenes.tabletop import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    CONTROL_HZ,
    CUBE_COLORS,
    PHYSICS_SUBSTEPS,
    TCP_SITE,
    SceneOptions,
    build_model,
)

#: Where cubes may be placed at reset: x, y ranges [m] in the world frame.
CUBE_REGION = ((0.13, 0.29), (-0.09, 0.09))
CUBE_MIN_DIST = 0.055  # [m] between cube centres at reset


class SimUnstableError(RuntimeError):
    """The physics produced NaN/Inf or MuJoCo raised a warning (the env was reset)."""


@dataclass(frozen=True)
class SimSnapshot:
    """What everyone but the sim owner may read: one instant of the sim, copied."""

    time: float  # [s] sim time
    tick: int  # control ticks since reset
    seed: int
    qpos: np.ndarray  # (nq,) full MuJoCo qpos
    joints: np.ndarray  # (6,) measured arm joints, SO-100 units
    target: np.ndarray  # (6,) commanded arm targets, SO-100 units
    xpos: np.ndarray  # (nbody, 3) [m] body positions, world frame
    xquat: np.ndarray  # (nbody, 4) body orientations, wxyz
    tcp: np.ndarray  # (3,) [m] tool centre point, world frame
    cubes: dict[str, np.ndarray] = field(default_factory=dict)  # colour -> (7,) pos + wxyz


class TabletopEnv:
    """The SO-100 tabletop under MuJoCo physics, stepped in control ticks."""

    def __init__(self, options: SceneOptions = SceneOptions()) -> None:
        self.options = options
        self.model = build_model(options)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])  # (6,)
        self._vadr = np.array([m.joint(j).dofadr[0] for j in ARM_JOINTS])  # (6,)
        self._act = np.array([m.actuator(a).id for a in ARM_ACTUATORS])  # (6,)
        self._cube_qadr = {c: m.joint(f"cube_{c}").qposadr[0] for c in CUBE_COLORS}
        self._cube_body = {c: m.body(f"cube_{c}").id for c in CUBE_COLORS}
        self._tcp = m.site(TCP_SITE).id
        self._home_key = m.key("home").id
        self.tick = 0
        self.seed = 0
        self.reset(0)

    # ---- reset -------------------------------------------------------------------------
    def reset(self, seed: int, cube_xy: dict[str, np.ndarray] | None = None) -> None:
        """Home pose, cubes at `cube_xy` (colour -> (2,) [m]) or placed at random from `seed`."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, self._home_key)
        self.seed = int(seed)
        self.tick = 0
        if cube_xy is None:
            cube_xy = sample_cube_xy(np.random.default_rng(seed), CUBE_COLORS)
        rng = np.random.default_rng(seed + 7919)
        for color, xy in cube_xy.items():
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            self.set_cube_pose(color, np.array([xy[0], xy[1], self.options.cube_half]), yaw)
        mujoco.mj_forward(self.model, self.data)

    def set_cube_pose(self, color: str, pos: np.ndarray, yaw: float = 0.0) -> None:
        """Place a cube at `pos` (3,) [m] with yaw [rad], at rest."""
        a = self._cube_qadr[color]
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        dof = self.model.joint(f"cube_{color}").dofadr[0]
        self.data.qvel[dof : dof + 6] = 0.0

    def set_arm(self, q_rad: np.ndarray) -> None:
        """Put the arm at joints `q_rad` (6,) [rad], at rest, its targets there too (held)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"arm joints must be 6 finite values [rad], got {q!r}")
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0
        self.data.ctrl[self._act] = q
        mujoco.mj_forward(self.model, self.data)

    # ---- stepping ------------------------------------------------------------------------
    def step(self, target: np.ndarray | None = None) -> None:
        """Advance one control tick. `target` (6,) SO-100 units, or None to hold the last one.

        Raises `SimUnstableError` (after resetting with the same seed) if the physics blows up.
        """
        if target is not None:
            t = np.asarray(target, dtype=np.float64)
            if t.shape != (6,) or not np.all(np.isfinite(t)):
                raise ValueError(f"arm target must be 6 finite SO-100 values, got {t!r}")
            self.data.ctrl[self._act] = so100_to_sim(t)
        for _ in range(PHYSICS_SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        self.tick += 1
        problem = self._instability()
        if problem:
            self.reset(self.seed)
            raise SimUnstableError(f"physics became unstable ({problem}); the scene was reset")

    def _instability(self) -> str:
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return "NaN in the state"
        bad = mujoco.mjtWarning
        for w in (bad.mjWARN_BADQPOS, bad.mjWARN_BADQVEL, bad.mjWARN_BADQACC, bad.mjWARN_BADCTRL):
            if d.warning[w].number > 0:
                return f"MuJoCo warning {w.name}"
        return ""

    # ---- reading ---------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Sim time since reset [s] (ticks / control rate, exact)."""
        return self.tick / CONTROL_HZ

    def joints(self) -> np.ndarray:
        """Measured arm joints (6,), SO-100 units."""
        return sim_to_so100(self.data.qpos[self._qadr])

    def joints_rad(self) -> np.ndarray:
        """Measured arm joints (6,) [rad]."""
        return self.data.qpos[self._qadr].copy()

    def target(self) -> np.ndarray:
        """Commanded arm targets (6,), SO-100 units."""
        return sim_to_so100(self.data.ctrl[self._act])

    def cube_pos(self, color: str) -> np.ndarray:
        """Cube centre (3,) [m], world frame."""
        return self.data.xpos[self._cube_body[color]].copy()

    def tcp_pos(self) -> np.ndarray:
        """Tool centre point between the finger pads (3,) [m], world frame."""
        return self.data.site_xpos[self._tcp].copy()

    def snapshot(self) -> SimSnapshot:
        d = self.data
        cubes = {c: np.concatenate([d.xpos[b], d.xquat[b]]) for c, b in self._cube_body.items()}
        return SimSnapshot(
            time=self.time,
            tick=self.tick,
            seed=self.seed,
            qpos=d.qpos.copy(),
            joints=self.joints(),
            target=self.target(),
            xpos=d.xpos.copy(),
            xquat=d.xquat.copy(),
            tcp=self.tcp_pos(),
            cubes=cubes,
        )


def sample_cube_xy(
    rng: np.random.Generator,
    colors: tuple[str, ...] = CUBE_COLORS,
    region: tuple[tuple[float, float], tuple[float, float]] = CUBE_REGION,
    min_dist: float = CUBE_MIN_DIST,
) -> dict[str, np.ndarray]:
    """Cube centres (colour -> (2,) [m]) drawn uniformly in `region`, `min_dist` apart."""
    (x0, x1), (y0, y1) = region
    placed: dict[str, np.ndarray] = {}
    for color in colors:
        for _ in range(1000):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if all(np.linalg.norm(xy - p) >= min_dist for p in placed.values()):
                placed[color] = xy
                break
        else:
            raise RuntimeError(f"could not place {len(colors)} cubes {min_dist} m apart")
    return placed


__all__ = ["CONTROL_HZ", "SimSnapshot", "SimUnstableError", "TabletopEnv", "sample_cube_xy"]
