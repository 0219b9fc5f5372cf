"""Does a policy look at the scene? Its first chunk against the scripted expert's, over layouts.

At an episode's first tick the arm is always in its home pose, so the state and the instruction
are the same for every layout of a task: only the camera images say where the cube is. For each
seeded layout this renders that first observation, asks the policy for a chunk, and runs the
scripted expert's episode to read the actions it commanded. Per joint, at chunk step `horizon`:

- `spread`: the policy's standard deviation across layouts over the expert's. The expert moves
  to where the cube is (spread 1); a policy that ignores the images heads for one place
  whatever the layout (spread near 0).
- `correlation`: Pearson's r of policy against expert across layouts (1: follows the cube).

Joint values are SO-100 units; `horizon` is control ticks (30 Hz).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from app.runtime.rollout import TickLog, run_episode
from policy.expert.scripted import ScriptedExpert
from policy.features import FEATURE_NAMES
from policy.types import Observation, Policy
from scenes.env import TabletopEnv
from scenes.render import CameraRenderer
from scenes.tasks import Task


@dataclass(frozen=True)
class Sensitivity:
    """The first chunk's dependence on the layout; arrays are per joint (6,)."""

    task: str
    seeds: tuple[int, ...]
    horizon: int  # [ticks]
    spread: np.ndarray  # policy std / expert std across layouts (nan: the expert holds still)
    correlation: np.ndarray  # Pearson r, policy against expert (nan likewise)

    def summary(self) -> dict[str, object]:
        return {
            "task": self.task,
            "layouts": len(self.seeds),
            "horizon": self.horizon,
            "spread": _nullable(self.spread),
            "correlation": _nullable(self.correlation),
            "mean_arm_spread": round(float(np.nanmean(self.spread[:3])), 3),
        }


#: Below this spread [SO-100 units] across layouts the expert holds a joint the same way
#: everywhere (the gripper while it approaches): no spread or correlation is reported for it.
STILL = 0.1


def _nullable(values: np.ndarray) -> dict[str, float | None]:
    return {
        n: None if np.isnan(v) else round(float(v), 3)
        for n, v in zip(FEATURE_NAMES, values, strict=True)
    }


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.std() < 1e-9 or b.std() < 1e-9:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def layout_sensitivity(
    policy: Policy,
    task: Task,
    seeds: Sequence[int],
    horizon: int = 30,
    on_layout: Callable[[int, int], None] | None = None,
) -> Sensitivity:
    """`policy`'s first chunk against the expert's commanded actions on `seeds` (at least 3)."""
    if len(seeds) < 3:
        raise ValueError("at least 3 layouts are needed for a spread")
    if not 0 <= horizon < policy.chunk_size:
        raise ValueError(f"horizon must be in [0, {policy.chunk_size}) (the policy's chunk)")
    env = TabletopEnv()
    renderer = CameraRenderer(env.model)
    ours, theirs = [], []
    try:
        for i, seed in enumerate(seeds):
            log = TickLog()
            run_episode(env, task, ScriptedExpert(env.model), seed=seed, on_tick=log)
            expert = np.asarray(log.actions)
            theirs.append(expert[min(horizon, len(expert) - 1)])
            env.reset(seed)
            task.initialize_episode(env, np.random.default_rng(seed))
            images = renderer.render(env.data.qpos.copy(), policy.cameras) if policy.cameras else {}
            policy.reset()
            cubes = env.snapshot().cubes if policy.needs_cubes else {}  # the expert's privilege
            obs = Observation(0, env.joints(), task.default_instruction, images, cubes)
            ours.append(policy.infer(obs).actions[horizon])
            if on_layout is not None:
                on_layout(i + 1, len(seeds))
    finally:
        renderer.close()
    p, e = np.asarray(ours), np.asarray(theirs)  # (N, 6)
    moves = e.std(0) >= STILL  # joints the expert moves differently per layout
    spread = np.where(moves, p.std(0) / np.maximum(e.std(0), STILL), np.nan)
    corr = np.array([_corr(p[:, j], e[:, j]) if moves[j] else np.nan for j in range(p.shape[1])])
    return Sensitivity(str(task.spec), tuple(seeds), horizon, spread, corr)


__all__ = ["Sensitivity", "layout_sensitivity"]
