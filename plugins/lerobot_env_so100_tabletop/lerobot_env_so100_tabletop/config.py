"""`--env.type=so100_tabletop`: lerobot's `EnvConfig` for the playground's tabletop.

``lerobot-eval --env.type=so100_tabletop --env.task='pick_place(green)' ...`` builds
`SO100TabletopEnv` (gym id `GYM_ID`) through `create_envs`. Episode i of a run gets seed
``--seed + i`` in lerobot-eval, as in ``smolvla-playground eval``: give both the same
``--seed`` and they run the same layouts.

Features follow the dataset writer (`policy.features`): ``agent_pos`` -> ``observation.state``
(6,) SO-100 units, ``pixels/<camera>`` -> ``observation.images.<camera>`` (H, W, 3) uint8,
``action`` (6,) SO-100 units. The env processors are identities: the env already speaks the
dataset's units, and actions go back as absolute joint targets in the same units.

``--env.cameras='[]'`` renders no camera at all (a state-only policy such as a privileged
expert); ``--env.torch_seed=0`` makes a stochastic policy's episodes reproducible one by one
(see `SO100TabletopEnvConfig.torch_seed`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_STATE

from policy.features import CAMERAS, FPS, IMAGE_SIZE, image_key
from scenes.tasks import TaskSpec

ENV_TYPE: Final = "so100_tabletop"
GYM_ID: Final = "gym_so100_tabletop/Tabletop-v0"
PACKAGE: Final = "lerobot_env_so100_tabletop"


def _pixels(camera: str) -> str:
    return f"pixels/{camera}"


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class SO100TabletopEnvConfig(EnvConfig):
    """The tabletop task to evaluate; times in control ticks at `fps` = 30 Hz."""

    task: str | None = "pick_place"  # a task spec: pick_place(green), stack(red,blue), sort
    fps: int = FPS  # [Hz] the control rate; the sim runs at nothing else
    instruction: str | None = None  # text given to the policy; default: the task's own
    episode_length: int | None = None  # [control ticks]; default: the task's time limit
    image_size: int = IMAGE_SIZE  # [px] square camera images, as recorded
    image_stride: int = 1  # [control ticks] render the cameras every N ticks, hold in between
    cameras: tuple[str, ...] = CAMERAS  # rendered and observed; () for a state-only policy
    #: Re-seed torch's global generator with this on every episode reset (None: leave it).
    #: lerobot's policies draw their sampling noise (SmolVLA's flow noise) from that generator
    #: and `lerobot-eval` seeds it once per run, so an episode's noise depends on every episode
    #: before it; with `torch_seed` it restarts each episode, as our SmolVLA backend's own
    #: generator does (`NOISE_SEED` = 0, restarted by `reset()`): give 0 to match
    #: `smolvla-playground eval` episode by episode. Opt-in because it is a side effect on
    #: process-global state: everything else in the process that draws from torch's generator
    #: (lerobot-train's dropout and augmentations when it evaluates in-process, another env)
    #: replays the same numbers after each reset. Exact at `--eval.batch_size=1` (a batch draws
    #: batched noise); refused with async envs, whose resets run in other processes.
    torch_seed: int | None = None
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task is None:
            raise ValueError("--env.task is required, e.g. pick_place, stack(red,blue), sort")
        # TaskError lists the valid ones; defaults filled in: pick_place -> pick_place(red)
        self.task = str(TaskSpec.parse(self.task).build().spec)
        if self.fps != FPS:
            raise ValueError(f"the tabletop runs at {FPS} Hz control ticks, got fps={self.fps}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1 tick, got {self.episode_length}")
        if self.image_stride < 1:
            raise ValueError(f"image_stride must be >= 1 tick, got {self.image_stride}")
        cams = self.cameras = tuple(self.cameras)  # draccus and callers may give a list
        if any(c not in CAMERAS for c in cams) or len(set(cams)) != len(cams):
            raise ValueError(f"cameras must be distinct names of {list(CAMERAS)}, got {cams}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(6,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(6,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in self.cameras:
            shape = (self.image_size, self.image_size, 3)
            self.features[_pixels(cam)] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
            self.features_map[_pixels(cam)] = image_key(cam)

    @property
    def package_name(self) -> str:
        """The module that registers `GYM_ID` (imported by lerobot if the id is missing)."""
        return PACKAGE

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "instruction": self.instruction,
            "episode_length": self.episode_length,
            "image_size": self.image_size,
            "image_stride": self.image_stride,
            "cameras": self.cameras,
            "torch_seed": self.torch_seed,
            "render_mode": self.render_mode,
        }

    def make_env(self) -> gym.Env:
        """One `SO100TabletopEnv`, through gymnasium's registry."""
        return gym.make(
            self.gym_id, disable_env_checker=self.disable_env_checker, **self.gym_kwargs
        )

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{"so100_tabletop": {0: VectorEnv}}``, like lerobot's default, except that an env
        whose episode ended does no more physics or rendering while the others finish
        (`FreezeAfterEpisodeEnd`: the rollout ignores those steps anyway). `torch_seed` needs
        the envs in this process: with async envs it raises ValueError."""
        import importlib

        if self.torch_seed is not None and use_async_envs and n_envs > 1:
            raise ValueError(
                "torch_seed re-seeds torch in the process that resets the env; async envs reset "
                "in worker processes: use --eval.use_async_envs=false or drop --env.torch_seed"
            )

        if self.gym_id not in gym.registry:
            importlib.import_module(self.package_name)
        fns = [freeze_after_episode_end(self.make_env) for _ in range(n_envs)]
        mode = gym.vector.AutoresetMode.SAME_STEP
        vec: gym.vector.VectorEnv
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="forkserver")
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
        return {self.type: {0: vec}}

    def get_env_processors(self) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
        """(pre, post) identities: observations and actions are already in dataset units."""
        return PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[])


__all__ = ["ENV_TYPE", "GYM_ID", "PACKAGE", "SO100TabletopEnvConfig"]
