"""A lerobot env plugin for the SmolVLA Playground's MuJoCo SO-100 tabletop.

lerobot 0.6.1's CLIs call `register_third_party_plugins()` at start-up: every installed
distribution whose name starts with ``lerobot_env_`` is imported by that name. Importing this
package registers `SO100TabletopEnvConfig` as ``--env.type=so100_tabletop`` and the gymnasium
id ``gym_so100_tabletop/Tabletop-v0`` (`SO100TabletopEnv`, built lazily from its entry point).

    lerobot-eval --policy.path=CKPT --env.type=so100_tabletop --env.task='pick_place(green)' \
        --eval.n_episodes=10 --eval.batch_size=1 --seed=0
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_env_so100_tabletop.config import ENV_TYPE, GYM_ID, SO100TabletopEnvConfig

if GYM_ID not in gym.registry:
    gym.register(
        id=GYM_ID,
        entry_point="lerobot_env_so100_tabletop.env:SO100TabletopEnv",
        disable_env_checker=True,
    )

__all__ = ["ENV_TYPE", "GYM_ID", "SO100TabletopEnvConfig"]
