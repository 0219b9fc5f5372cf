"""`run_episode`: headless, step-locked episodes on the real tabletop physics."""

from __future__ import annotations

import numpy as np
import pytest

from app.runtime.rollout import EpisodeResult, drive_policy, run_episode
from policy.types import ActionChunk, Observation
from scenes.env import TabletopEnv
from scenes.so100 import MOTOR_NAMES

PAN = MOTOR_NAMES.index("shoulder_pan")


class PanTask:
    """Stand-in for a `scenes.tasks` task: succeed once the base has turned `goal_deg`."""

    default_instruction = "turn left"
    colors: tuple[str, ...] = ()  # no cube to place

    def __init__(self, goal_deg: float = 20.0, time_limit_s: float = 4.0) -> None:
        self.goal_deg = goal_deg
        self.time_limit_s = time_limit_s
        self.initialized_with: list[int] = []

    def initialize_episode(self, env: TabletopEnv, rng: np.random.Generator) -> None:
        self.initialized_with.append(int(rng.integers(1 << 30)))

    def placed(self, color: str, cubes: object) -> bool:
        return False

    def success(self, env: TabletopEnv) -> bool:
        return bool(env.joints()[PAN] >= self.goal_deg)


class PanPolicy:
    """Turns the base 0.5 deg per action from the measured joints."""

    name = "pan"
    chunk_size = 50
    needs_cubes = False

    def __init__(self, cameras: tuple[str, ...] = (), fail: bool = False) -> None:
        self.cameras = cameras
        self.fail = fail
        self.calls: list[Observation] = []

    def infer(self, obs: Observation) -> ActionChunk:
        self.calls.append(obs)
        k = np.arange(1, self.chunk_size + 1)  # (H,)
        actions = np.repeat(obs.state[None, :], self.chunk_size, axis=0)  # (H, 6)
        actions[:, PAN] += 0.5 * k
        if self.fail:
            actions[:] = np.nan
        return ActionChunk(obs.timestep, actions, obs.task)

    def reset(self) -> None:
        self.calls.clear()


def test_episode_succeeds_and_stops_at_success(env: TabletopEnv) -> None:
    task, policy = PanTask(), PanPolicy()
    r = run_episode(env, task, policy, seed=3, latency_s=0.5, threshold=0.7)
    assert r.success and r.time_s < task.time_limit_s and r.ticks == env.tick
    assert r.waiting_ticks == 15 and r.idle_ticks == 0  # only the first chunk's wait
    assert r.actions == r.ticks - r.waiting_ticks
    assert r.chunks >= 2 and r.mean_latency_s == pytest.approx(0.5)
    assert policy.calls[0].task == "turn left" and policy.calls[0].timestep == 0
    assert len(task.initialized_with) == 1


def test_same_seed_same_episode(env: TabletopEnv) -> None:
    def once() -> tuple[EpisodeResult, np.ndarray]:
        r = run_episode(env, PanTask(), PanPolicy(), seed=5, latency_s=0.3, instruction="go")
        return r, env.joints()

    (r1, q1), (r2, q2) = once(), once()
    assert r1 == r2 and np.array_equal(q1, q2)


def test_on_tick_sees_every_tick_before_it_steps(env: TabletopEnv) -> None:
    seen: list[tuple[int, int, bool]] = []

    def on_tick(e: TabletopEnv, action: np.ndarray | None, obs: Observation | None) -> None:
        assert obs is not None
        seen.append((e.tick, obs.timestep, action is None))

    r = run_episode(env, PanTask(time_limit_s=1.0), PanPolicy(), seed=0, latency_s=0.2,
                    on_tick=on_tick)  # fmt: skip
    assert [s[0] for s in seen] == list(range(r.ticks)) == [s[1] for s in seen]
    assert [s[2] for s in seen] == [True] * 6 + [False] * (r.ticks - 6)  # 0.2 s = 6 ticks held


def test_a_policy_error_holds_the_arm_to_the_time_limit(env: TabletopEnv) -> None:
    env.reset(0)
    home = env.joints()
    r = run_episode(env, PanTask(time_limit_s=1.0), PanPolicy(fail=True), seed=0)
    assert not r.success and r.errors == 1 and r.actions == 0 and r.time_s == 1.0
    np.testing.assert_allclose(env.joints(), home, atol=1.0)  # [deg]: it held


@pytest.mark.slow  # software rendering: about 0.25 s a frame
def test_camera_policies_get_images(env: TabletopEnv) -> None:
    policy = PanPolicy(cameras=("top",))
    run_episode(env, PanTask(time_limit_s=0.5), policy, seed=0, threshold=0.0)
    assert len(policy.calls) == 1
    image = policy.calls[0].images["top"]
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8 and image.std() > 1.0


def test_drive_policy_hands_over_the_state_it_reached(env: TabletopEnv) -> None:
    """`demos --start policy`: a policy drives for some ticks without a reset, the episode
    then goes on from there; it stops early, and says so, if the task succeeds first."""
    env.reset(0)
    start = env.joints()[PAN]
    assert not drive_policy(env, PanTask(goal_deg=90.0), PanPolicy(), ticks=20)
    assert env.tick == 20 and env.joints()[PAN] > start + 1.0  # turned, not reset
    task = PanTask(goal_deg=start + 3.0)
    assert drive_policy(env, task, PanPolicy(), ticks=300)
    assert env.tick < 320 and task.success(env)
    assert task.initialized_with == []  # the scene was not re-initialised
