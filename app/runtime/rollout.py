"""Headless, step-locked episodes: a policy drives the tabletop through the `AsyncController`.

Compute latency is emulated in sim time (`InlineWorker`): a chunk requested at tick t becomes
available at tick t + ceil(latency_s * fps) while the arm keeps executing (or holds), so the
result of an episode depends on its seed and settings only, never on the wall clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np

from app.runtime.observe import SnapshotCameras, observation
from policy.runtime.controller import AsyncConfig, AsyncController, ControllerStatus
from policy.runtime.workers import InlineWorker
from policy.types import Observation, Policy
from scenes.env import TabletopEnv
from scenes.tabletop import CONTROL_HZ, CUBE_COLORS
from scenes.tasks import CubePoses, cube_poses

LIFT_M: Final = 0.03  # [m] a cube this far above its start has been picked up (grounding)

#: Called every tick before the env steps: (env, target (6,) or None = hold, observation).
OnTick = Callable[[TabletopEnv, np.ndarray | None, Observation | None], None]


class Task(Protocol):
    """What `run_episode` needs of a task (see `scenes.tasks`)."""

    time_limit_s: float  # [s] of sim time
    default_instruction: str
    colors: tuple[str, ...]  # the cubes the task is about

    def placed(self, color: str, cubes: CubePoses) -> bool: ...

    def initialize_episode(self, env: TabletopEnv, rng: np.random.Generator) -> None: ...

    def success(self, env: TabletopEnv) -> bool: ...


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's outcome; ticks are control ticks (1 / CONTROL_HZ s each)."""

    seed: int
    success: bool
    time_s: float  # [s] sim time when it ended (success or the time limit)
    ticks: int
    actions: int  # ticks that executed a policy action
    idle_ticks: int  # held with an empty queue after the first chunk arrived
    waiting_ticks: int  # every held tick while running, the first chunk's wait included
    chunks: int  # chunks merged
    mean_latency_s: float  # [s] sim-time latency of the chunks (nan if none arrived)
    errors: int  # policy errors (each stops the run: the arm holds until the time limit)
    lifted: str | None = None  # the first cube raised LIFT_M above where it started, or None
    placed: tuple[str, ...] = ()  # the task's cubes where it wants them when the episode ended

    def __post_init__(self) -> None:
        if not 0 <= self.idle_ticks <= self.waiting_ticks <= self.ticks:
            raise ValueError(f"inconsistent tick counts in {self}")


class TickLog:
    """`on_tick` hook: the sim state, measured joints and commanded targets of every tick."""

    def __init__(self) -> None:
        self.qpos: list[np.ndarray] = []  # (nq,) each
        self.states: list[np.ndarray] = []  # (6,) SO-100 units
        self.actions: list[np.ndarray] = []  # (6,) SO-100 units

    def __call__(
        self, env: TabletopEnv, action: np.ndarray | None, obs: Observation | None
    ) -> None:
        self.qpos.append(env.data.qpos.copy())
        self.states.append(env.joints())
        self.actions.append(env.target() if action is None else np.asarray(action, float))


def run_episode(
    env: TabletopEnv,
    task: Task,
    policy: Policy,
    *,
    seed: int,
    instruction: str | None = None,
    latency_s: float = 0.0,
    threshold: float = 0.7,
    aggregate: str = "weighted_average",
    on_tick: OnTick | None = None,
    on_reset: Callable[[TabletopEnv], None] | None = None,
) -> EpisodeResult:
    """Reset `env` and `task` from `seed`, run `policy` on `instruction` (default: the task's)
    until success or `task.time_limit_s`, with `latency_s` [s] of step-locked compute latency.

    `on_tick` (e.g. a recorder) is called every tick with the observation of that tick
    (built every tick only when `on_tick` is given; otherwise only when a chunk is requested).
    `on_reset` may change the scene after the reset, before the first tick (e.g. a recovery
    start, `policy.expert.recovery`).
    """
    env.reset(seed)
    task.initialize_episode(env, np.random.default_rng(seed))
    if on_reset is not None:
        on_reset(env)
    max_ticks = math.ceil(task.time_limit_s * CONTROL_HZ - 1e-9)
    text = instruction if instruction is not None else task.default_instruction
    config = AsyncConfig(threshold=threshold, aggregate=aggregate)
    success, lifted, s = _drive(env, task, policy, text, config, latency_s, max_ticks, on_tick)
    cubes = cube_poses(env)
    return EpisodeResult(
        seed=seed,
        success=success,
        time_s=env.time,
        ticks=env.tick,
        actions=s.actions_executed,
        idle_ticks=s.idle_ticks,
        waiting_ticks=s.waiting_ticks,
        chunks=s.chunks_received,
        mean_latency_s=s.latency_mean_s,
        errors=s.errors,
        lifted=lifted,
        placed=tuple(c for c in task.colors if task.placed(c, cubes)),
    )


def drive_policy(
    env: TabletopEnv,
    task: Task,
    policy: Policy,
    *,
    ticks: int,
    instruction: str | None = None,
    threshold: float = 0.7,
    aggregate: str = "weighted_average",
) -> bool:
    """Run `policy` on `env` as it is (no reset) for at most `ticks` control ticks, as
    `run_episode` does; True if the task succeeded on the way (the run stops there).

    For a start that hands a policy's own state over to the expert (`demos --start policy`):
    the demo then begins where the policy left the arm and the cubes."""
    text = instruction if instruction is not None else task.default_instruction
    config = AsyncConfig(threshold=threshold, aggregate=aggregate)
    success, _, _ = _drive(env, task, policy, text, config, 0.0, env.tick + ticks, None)
    return success


def _drive(
    env: TabletopEnv,
    task: Task,
    policy: Policy,
    text: str,
    config: AsyncConfig,
    latency_s: float,
    max_ticks: int,
    on_tick: OnTick | None,
) -> tuple[bool, str | None, ControllerStatus]:
    """Step `env` under `policy` until success or tick `max_ticks`: (success, the first cube
    lifted or None, the controller's final status)."""
    policy.reset()
    cameras = SnapshotCameras(env.model, policy.cameras)  # renders only if cameras are named
    controller = AsyncController(
        InlineWorker(policy, latency_s, CONTROL_HZ), policy.chunk_size, config
    )
    controller.start(text)
    latest: dict[int, Observation] = {}  # tick -> its observation, built at most once

    def observe(text: str) -> Observation:
        if env.tick not in latest:
            latest.clear()
            snap = env.snapshot()
            latest[env.tick] = cameras(observation(snap, text), snap)
        return latest[env.tick]

    success = False
    start_z = {c: float(env.cube_pos(c)[2]) for c in CUBE_COLORS}  # [m]
    lifted: str | None = None
    try:
        while env.tick < max_ticks:
            obs = observe(text) if on_tick is not None else None
            action = controller.step(env.tick, observe)
            if on_tick is not None:
                on_tick(env, action, obs)
            env.step(action)
            if lifted is None:
                lifted = next(
                    (c for c in CUBE_COLORS if env.cube_pos(c)[2] - start_z[c] > LIFT_M), None
                )
            if task.success(env):
                success = True
                break
    finally:
        cameras.close()
    return success, lifted, controller.status()
