"""A loaded policy's first chunk from a seeded tabletop, rendered as the app renders it."""

from __future__ import annotations

import numpy as np

from policy.types import Observation, Policy
from scenes.env import TabletopEnv
from scenes.render import CameraRenderer
from scenes.so100 import so100_limits
from scenes.tabletop import CAMERAS


def first_chunk(policy: Policy, env: TabletopEnv, instruction: str) -> np.ndarray:
    """`policy.infer` on both cameras of `env` as it stands: actions (T, 6) [SO-100 units],
    checked finite and inside the arm's joint limits."""
    renderer = CameraRenderer(env.model)
    try:
        images = renderer.render(env.data.qpos.copy(), CAMERAS)
    finally:
        renderer.close()
    actions = policy.infer(Observation(0, env.joints(), instruction, images)).actions
    lim = so100_limits()
    assert np.isfinite(actions).all()
    assert ((actions >= lim[:, 0] - 1e-3) & (actions <= lim[:, 1] + 1e-3)).all()
    return actions
