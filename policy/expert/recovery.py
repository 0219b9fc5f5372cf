"""Recovery starts: demonstrations that begin where a failing policy ends up.

A policy trained on demos that all start at home and go straight to the goal never sees what to
do after a miss: the measured failure of the starter is an arm that closed on nothing and
carried it to the bin, then waited there (`benchmarks/README.md`). The scripted expert replans
from any state, so starting some demos from such states records the correction: open, go back
to the cube, grasp, place. `place_arm_for_recovery` puts the arm (never the cubes) in one of

- `bin`: above the bin, jaws shut on nothing (the observed failure);
- `missed`: beside and above the instructed cube, jaws shut (a grasp that missed);
- `random`: anywhere above the table, jaws anywhere between shut and open.

Poses are solved by IK with the fingers down, high enough that no link starts inside a cube or
the bin's walls. Lengths [m], angles [rad], the gripper in SO-100 units (0 shut, 32 open).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from policy.expert.grasp import GRIP_OPEN, GRIP_SHUT
from scenes.env import CUBE_REGION, TabletopEnv
from scenes.ik import ArmIK, fingers_down_quat
from scenes.so100 import sim_to_so100, so100_to_sim
from scenes.tabletop import BIN_POS, HOME_QPOS

#: Kinds of start and how often each is drawn.
KINDS: Final = {"bin": 0.4, "missed": 0.4, "random": 0.2}
MISS_XY: Final = (0.02, 0.045)  # [m] TCP distance from the cube centre in a `missed` start
TCP_Z: Final = {"bin": (0.07, 0.11), "missed": (0.05, 0.09), "random": (0.06, 0.13)}  # [m]
IK_TOL: Final = 0.01  # [m] a pose IK cannot reach this closely is drawn again


def place_arm_for_recovery(
    env: TabletopEnv,
    color: str,
    rng: np.random.Generator,
    ik: ArmIK | None = None,
    kind: str | None = None,
) -> str:
    """Move `env`'s arm to a recovery start for the task on cube `color`; the kind (drawn from
    `KINDS` unless given).

    Call after the episode's reset (the cubes where they start). Raises `ValueError` for an
    unknown kind, `RuntimeError` if no reachable pose is found in 20 draws."""
    ik = ik or ArmIK(env.model)
    if kind is None:
        kind = str(rng.choice(list(KINDS), p=list(KINDS.values())))
    elif kind not in KINDS:
        raise ValueError(f"unknown recovery start {kind!r}; one of {', '.join(KINDS)}")
    for _ in range(20):
        pos, grip = _draw(kind, env.cube_pos(color), rng)
        quat = fingers_down_quat(float(rng.uniform(-np.pi / 2, np.pi / 2)))
        r = ik.solve(HOME_QPOS, pos, quat, orientation_cost=0.3)
        if r.pos_err < IK_TOL:
            q = sim_to_so100(r.q)
            q[5] = grip
            env.set_arm(so100_to_sim(q))
            return kind
    raise RuntimeError(f"no reachable {kind} start found near {pos}")


def _draw(kind: str, cube: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A TCP position (3,) [m] and a gripper value (SO-100 units) for a start of `kind`."""
    z = rng.uniform(*TCP_Z[kind])
    if kind == "bin":
        xy = np.asarray(BIN_POS) + rng.uniform(-0.03, 0.03, 2)
        return np.r_[xy, z], float(rng.uniform(0.0, GRIP_SHUT))
    if kind == "missed":
        angle = rng.uniform(-np.pi, np.pi)
        xy = cube[:2] + rng.uniform(*MISS_XY) * np.array([np.cos(angle), np.sin(angle)])
        return np.r_[xy, z], float(rng.uniform(0.0, GRIP_SHUT))
    (x0, x1), (y0, y1) = CUBE_REGION
    xy = np.array([rng.uniform(x0, x1), rng.uniform(y0 - 0.08, y1)])  # towards the bin too
    return np.r_[xy, z], float(rng.uniform(0.0, GRIP_OPEN))


__all__ = ["KINDS", "place_arm_for_recovery"]
