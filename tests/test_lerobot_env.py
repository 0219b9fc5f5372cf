"""The lerobot env plugin (`plugins/lerobot_env_so100_tabletop`): discovered by lerobot, passes
gymnasium's checker, speaks the dataset writer's keys and units, lays out our eval's episodes,
steps the same as our eval, and `lerobot-eval` runs on it offline.

Needs the plugin installed (scripts/install.sh: ``uv pip install --no-deps -e
plugins/lerobot_env_so100_tabletop``) and EGL rendering.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from policy.features import ACTION, FEATURE_NAMES, IMAGE_SIZE, STATE, dataset_features
from policy.types import ActionChunk, Observation, Policy
from scenes.env import TabletopEnv
from scenes.so100 import sim_to_so100, so100_limits
from scenes.tabletop import HOME_QPOS
from scenes.tasks import CubePoses, Task, TaskError, make_task

PLUGIN = "lerobot_env_so100_tabletop"


@pytest.fixture(scope="module")
def plugin() -> Any:
    """The plugin module as lerobot's CLIs import it: by distribution name."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    if PLUGIN not in sys.modules:
        pytest.fail(f"{PLUGIN} is not installed: run scripts/install.sh")
    return sys.modules[PLUGIN]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from policy.smolvla.offline import build_random_pretrained

    cache = tmp_path_factory.mktemp("cache")
    return build_random_pretrained(cache / "pm", "tiny", cache_dir=cache)


def test_lerobot_discovers_the_env_type_and_gym_id(plugin: Any) -> None:
    import gymnasium as gym
    from lerobot.envs.configs import EnvConfig

    assert EnvConfig.get_choice_class("so100_tabletop") is plugin.SO100TabletopEnvConfig
    assert plugin.GYM_ID in gym.registry
    cfg = plugin.SO100TabletopEnvConfig(task="stack(green,red)")
    assert cfg.task == "stack(green,red)" and cfg.gym_id == plugin.GYM_ID
    env = cfg.make_env()
    try:
        assert env.unwrapped.task_description == "stack the green cube on the red cube"
        assert env.unwrapped._max_episode_steps == 600  # 20 s at 30 Hz, as our eval
    finally:
        env.close()
    with pytest.raises(TaskError, match="did you mean 'stack'"):
        plugin.SO100TabletopEnvConfig(task="stak")


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")  # absolute targets [deg]
@pytest.mark.parametrize("cameras", [("top", "wrist"), ()])
def test_gymnasium_env_checker_passes(plugin: Any, cameras: tuple[str, ...]) -> None:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make(plugin.GYM_ID, task="sort", image_size=64, cameras=cameras)
    try:
        check_env(env.unwrapped)
    finally:
        env.close()


def test_cameras_off_renders_nothing(plugin: Any) -> None:
    """``--env.cameras='[]'``: a state-only observation, no image features, no GL context."""
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = plugin.SO100TabletopEnvConfig(task="pick_place", cameras=[])
    assert cfg.cameras == () and set(env_to_policy_features(cfg)) == {ACTION, STATE}
    env = cfg.make_env()
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, *_ = env.step(obs["agent_pos"])
        assert set(obs) == {"agent_pos"} and env.unwrapped._renderer is None
        assert set(preprocess_observation(obs)) == {STATE}
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"cameras must be distinct names of \['top', 'wrist'\]"):
        plugin.SO100TabletopEnvConfig(cameras=["side"])
    with pytest.raises(ValueError, match="async envs"):
        plugin.SO100TabletopEnvConfig(torch_seed=0).create_envs(2, use_async_envs=True)


def test_keys_and_units_are_the_dataset_writers(plugin: Any) -> None:
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    from scenes.render import CameraRenderer

    cfg = plugin.SO100TabletopEnvConfig(task="pick_place")
    written = dataset_features()
    features = env_to_policy_features(cfg)
    assert set(features) == set(written)
    for key, ft in features.items():
        shape = written[key]["shape"]  # images (H, W, 3) in the dataset, (3, H, W) for policies
        assert ft.shape == (shape if len(shape) == 1 else (shape[2], shape[0], shape[1])), key
    assert written[STATE]["names"] == written[ACTION]["names"] == list(FEATURE_NAMES)

    env = cfg.make_env()
    try:
        sim: TabletopEnv = env.unwrapped.sim
        lim = so100_limits()
        np.testing.assert_array_equal(env.action_space.low, lim[:, 0].astype(np.float32))
        np.testing.assert_array_equal(env.action_space.high, lim[:, 1].astype(np.float32))
        obs, _ = env.reset(seed=4)
        # the home pose in SO-100 units (degrees, gripper 0..100), float32 like the writer's
        assert obs["agent_pos"].dtype == np.float32
        np.testing.assert_allclose(obs["agent_pos"], sim_to_so100(HOME_QPOS), atol=1e-4)
        np.testing.assert_array_equal(obs["agent_pos"], sim.joints().astype(np.float32))
        renderer = CameraRenderer(sim.model, IMAGE_SIZE, IMAGE_SIZE)  # what the writer records
        try:
            expected = renderer.render(sim.data.qpos, ("top", "wrist"))
        finally:
            renderer.close()
        for cam, img in expected.items():
            assert obs["pixels"][cam].dtype == np.uint8
            np.testing.assert_array_equal(obs["pixels"][cam], img)
        batch = preprocess_observation({k: v for k, v in obs.items()})  # lerobot's renaming
        assert set(batch) == set(written) - {ACTION}
        assert batch["observation.images.top"].shape == (1, 3, IMAGE_SIZE, IMAGE_SIZE)
        assert float(batch["observation.images.top"].max()) <= 1.0
        assert env.render().shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
    finally:
        env.close()


@dataclass
class _Hold:
    """A policy that holds the home pose (chunks of one action), cameras off."""

    name: str = "hold"
    chunk_size: int = 1
    cameras: tuple[str, ...] = ()
    needs_cubes: bool = False

    def infer(self, obs: Observation) -> ActionChunk:
        return ActionChunk(obs.timestep, np.asarray(obs.state)[None], obs.task)

    def reset(self) -> None:
        pass


@dataclass(frozen=True)
class _Short:
    """`task` with a shorter time limit [s] (the rest delegated)."""

    task: Task
    time_limit_s: float

    @property
    def default_instruction(self) -> str:
        return self.task.default_instruction

    @property
    def colors(self) -> tuple[str, ...]:
        return self.task.colors

    def placed(self, color: str, cubes: CubePoses) -> bool:
        return self.task.placed(color, cubes)

    def initialize_episode(self, env: TabletopEnv, rng: np.random.Generator) -> None:
        self.task.initialize_episode(env, rng)

    def success(self, env: TabletopEnv) -> bool:
        return self.task.success(env)


@pytest.mark.parametrize(("spec", "seed"), [("pick_place", 0), ("sort", 7), ("stack", 1000)])
def test_seeded_reset_is_our_evals_layout(plugin: Any, spec: str, seed: int) -> None:
    from app.runtime.rollout import run_episode

    seen: list[np.ndarray] = []  # qpos at tick 0 of our eval's episode

    def first_tick(env: TabletopEnv, _action: object, _obs: object) -> None:
        if env.tick == 0:
            seen.append(env.data.qpos.copy())

    task = make_task(spec)
    run_episode(TabletopEnv(), _Short(task, 0.1), _Hold(), seed=seed, on_tick=first_tick)
    env = plugin.SO100TabletopEnvConfig(task=spec).make_env()
    try:
        env.reset(seed=seed)
        np.testing.assert_array_equal(env.unwrapped.sim.data.qpos, seen[0])
        env.reset(seed=seed + 1)
        assert not np.array_equal(env.unwrapped.sim.data.qpos, seen[0])
    finally:
        env.close()


class _Recorder:
    """Delegates to a `Policy` and keeps every chunk it returned."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.name, self.chunk_size = policy.name, policy.chunk_size
        self.cameras, self.needs_cubes = policy.cameras, policy.needs_cubes
        self.chunks: list[np.ndarray] = []

    def infer(self, obs: Observation) -> ActionChunk:
        chunk = self.policy.infer(obs)
        self.chunks.append(chunk.actions)
        return chunk

    def reset(self) -> None:
        self.policy.reset()


@dataclass(frozen=True)
class _LerobotTiny:
    """The tiny checkpoint as lerobot-eval builds it: policy, its processors, the env's."""

    policy: Any  # SmolVLAPolicy
    pre: Any
    post: Any
    env_pre: Any
    env_post: Any

    def rollout(self, vec: Any, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """lerobot's `rollout` of one episode at batch 1: (executed actions (ticks, 6) SO-100
        units, final qpos)."""
        from lerobot.scripts.lerobot_eval import rollout

        data = rollout(
            vec, self.policy, self.env_pre, self.env_post, self.pre, self.post, seeds=[seed]
        )
        qpos = vec.envs[0].unwrapped.sim.data.qpos.copy()
        return data[ACTION][0].numpy().astype(np.float64), qpos


@pytest.fixture(scope="module")
def lerobot_tiny(plugin: Any, tiny_ckpt: Path) -> _LerobotTiny:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = plugin.SO100TabletopEnvConfig(task="pick_place")
    policy_cfg = PreTrainedConfig.from_pretrained(tiny_ckpt)
    policy_cfg.pretrained_path = tiny_ckpt
    policy_cfg.device = "cpu"
    policy = make_policy(policy_cfg, env_cfg=cfg)
    pre, post = make_pre_post_processors(
        policy_cfg,
        pretrained_path=str(tiny_ckpt),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    return _LerobotTiny(policy, pre, post, *make_env_pre_post_processors(cfg, policy_cfg))


@pytest.fixture(scope="module")
def tiny_stock(tiny_ckpt: Path) -> Policy:
    """Our backend on lerobot's inference path (`--inference stock`)."""
    from policy.smolvla.backend import SmolVLABackend

    return SmolVLABackend.load(tiny_ckpt, device="cpu", fast=None)


def test_lerobot_rollout_steps_like_our_sync_eval(
    plugin: Any, lerobot_tiny: _LerobotTiny, tiny_stock: Policy
) -> None:
    """Same checkpoint, episode seed and noise stream: lerobot's rollout on the plugin executes
    the same actions and ends in the same state as our eval's synchronous episode."""
    import policy.smolvla.backend as backend_module
    from app.runtime.rollout import run_episode

    seed, ticks = 5, 60  # two chunks of 50; cameras rendered at ticks 0 and 50 only
    cfg = plugin.SO100TabletopEnvConfig(task="pick_place", episode_length=ticks, image_stride=50)
    vec = cfg.create_envs(1)["so100_tabletop"][0]
    # lerobot draws the flow-matching noise from torch's global generator; our backend draws it
    # from the global one too, or from its own generator re-seeded with NOISE_SEED per episode
    noise_seed = int(getattr(backend_module, "NOISE_SEED", 0))
    torch.manual_seed(noise_seed)
    theirs, their_qpos = lerobot_tiny.rollout(vec, seed)  # (ticks, 6) SO-100 units
    assert np.ptp(theirs, axis=0).max() > 1.0  # the arm is driven, not held
    vec.close()

    ours = _Recorder(tiny_stock)
    env = TabletopEnv()
    torch.manual_seed(noise_seed)
    result = run_episode(
        env, _Short(make_task("pick_place"), ticks / 30), ours, seed=seed, threshold=0.0
    )
    assert result.ticks == theirs.shape[0] == ticks and len(ours.chunks) == 2
    lim = so100_limits()
    np.testing.assert_array_equal(
        np.concatenate(ours.chunks)[:ticks], np.clip(theirs, lim[:, 0], lim[:, 1])
    )
    np.testing.assert_array_equal(env.data.qpos, their_qpos)
    assert not result.success


def test_torch_seed_matches_our_eval_episode_after_episode(
    plugin: Any, lerobot_tiny: _LerobotTiny, tiny_stock: Policy
) -> None:
    """``--env.torch_seed=0`` at batch 1, no seeding by hand: lerobot's rollout and our
    synchronous stock eval execute the same actions on two consecutive episodes. Without it,
    lerobot's second episode draws the noise that follows the first's and no longer matches."""
    from app.runtime.rollout import run_episode

    seeds, ticks = (5, 6), 60  # two chunks of 50 per episode
    lim = so100_limits()
    task = _Short(make_task("pick_place"), ticks / 30)

    def lerobot(torch_seed: int | None) -> list[tuple[np.ndarray, np.ndarray]]:
        cfg = plugin.SO100TabletopEnvConfig(
            task="pick_place", episode_length=ticks, image_stride=50, torch_seed=torch_seed
        )
        vec = cfg.create_envs(1)["so100_tabletop"][0]
        try:
            return [lerobot_tiny.rollout(vec, s) for s in seeds]  # one vector env, as eval's
        finally:
            vec.close()

    torch.manual_seed(1234)
    torch.rand(17)  # whatever state the process left the global generator in
    theirs = lerobot(torch_seed=0)
    ours = _Recorder(tiny_stock)
    env = TabletopEnv()
    for seed, (actions, qpos) in zip(seeds, theirs, strict=True):
        ours.chunks.clear()
        result = run_episode(env, task, ours, seed=seed, threshold=0.0)
        assert result.ticks == actions.shape[0] == ticks and len(ours.chunks) == 2
        np.testing.assert_array_equal(
            np.concatenate(ours.chunks)[:ticks], np.clip(actions, lim[:, 0], lim[:, 1])
        )
        np.testing.assert_array_equal(env.data.qpos, qpos)
    assert not np.array_equal(theirs[0][0], theirs[1][0])  # two layouts, two trajectories

    torch.manual_seed(0)  # the first episode's noise by hand, the second's left to lerobot
    unseeded = lerobot(torch_seed=None)
    np.testing.assert_array_equal(unseeded[0][0], theirs[0][0])
    assert not np.array_equal(unseeded[1][0], theirs[1][0])


@pytest.mark.slow
def test_lerobot_eval_runs_offline(plugin: Any, tiny_ckpt: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    exe = Path(sys.executable).with_name("lerobot-eval")
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", MUJOCO_GL="egl",
               OMP_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")  # fmt: skip
    cmd = [
        str(exe),
        f"--policy.path={tiny_ckpt}",
        "--policy.device=cpu",
        "--env.type=so100_tabletop",
        "--env.task=pick_place(green)",
        "--env.episode_length=15",  # [ticks]: 0.5 s episodes keep the test short
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        "--seed=3",
        f"--output_dir={out}",
    ]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0
    assert info["per_task"][0]["task_group"] == "so100_tabletop"
    assert len(overall["video_paths"]) == 2
    assert all(Path(p).stat().st_size > 0 for p in overall["video_paths"])
