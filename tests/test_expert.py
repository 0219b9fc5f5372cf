"""The scripted expert and its IK: convergence, limits, and whole episodes that succeed."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from policy.expert.grasp import quat_yaw
from policy.expert.instructions import InstructionError
from policy.expert.scripted import ExpertConfig, ScriptedExpert
from policy.types import ActionChunk, Observation
from scenes.env import TabletopEnv
from scenes.ik import ArmIK, fingers_down_quat
from scenes.so100 import JOINT_RANGES_RAD, so100_limits
from scenes.tabletop import CONTROL_HZ, CUBE_HALF, HOME_QPOS
from scenes.tasks import Task, make_task


@pytest.fixture(scope="module")
def expert(env: TabletopEnv) -> ScriptedExpert:
    return ScriptedExpert(env.model)


# ---- IK ------------------------------------------------------------------------------------
def test_ik_error_falls_and_reaches_a_5cm_target(env: TabletopEnv) -> None:
    ik = ArmIK(env.model)
    tcp0, _ = ik.forward(HOME_QPOS)
    target = tcp0 + np.array([0.03, 0.03, -0.0283])  # about 5 cm away
    one = ik.solve(HOME_QPOS, target, max_iters=1)
    assert one.pos_err < np.linalg.norm(target - tcp0)
    r = ik.solve(HOME_QPOS, target, pos_tol=1e-4)
    assert r.pos_err < 1e-3 and r.iterations <= 10
    tcp, _ = ik.forward(r.q)
    np.testing.assert_allclose(tcp, target, atol=1e-3)


@pytest.mark.parametrize("yaw_deg", [60.0, 90.0, 135.0])
def test_ik_fingers_down_with_yaw(env: TabletopEnv, yaw_deg: float) -> None:
    ik = ArmIK(env.model)
    yaw = np.radians(yaw_deg)
    target = np.array([0.22, 0.05, 0.05])
    r = ik.solve(HOME_QPOS, target, fingers_down_quat(yaw))
    assert r.pos_err < 1e-3 and r.rot_err < 1e-2 and r.iterations <= 30
    tcp, R = ik.forward(r.q)
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-2)  # fingers (-y) point down
    np.testing.assert_allclose(R[:, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-2)


def test_ik_unreachable_target_respects_limits(env: TabletopEnv) -> None:
    ik = ArmIK(env.model)
    before = env.data.qpos.copy()
    target = np.array([0.8, 0.3, 0.4])  # far out of reach
    r = ik.solve(HOME_QPOS, target, fingers_down_quat(0.0))
    lo, hi = JOINT_RANGES_RAD.T
    assert np.all(r.q >= lo - 1e-9) and np.all(r.q <= hi + 1e-9)
    tcp, _ = ik.forward(r.q)
    home_tcp, _ = ik.forward(HOME_QPOS)
    assert np.linalg.norm(tcp - target) < np.linalg.norm(home_tcp - target)  # got closer
    assert r.pos_err > 0.3
    np.testing.assert_array_equal(env.data.qpos, before)  # its own MjData


# ---- the expert ----------------------------------------------------------------------------
def _observe(env: TabletopEnv, instruction: str) -> Observation:
    snap = env.snapshot()
    return Observation(env.tick, snap.joints, instruction, cubes=snap.cubes)


def _start(env: TabletopEnv, task: str, instruction: str, *args: str) -> Observation:
    """Seed 0 of `task` (e.g. "pick_place", "red") set up; its first observation."""
    env.reset(0)
    make_task(task, *args).initialize_episode(env, np.random.default_rng(0))
    return _observe(env, instruction)


def run_episode(
    env: TabletopEnv, expert: ScriptedExpert, task: Task, seed: int, mid_task=None
) -> bool:
    """reset, then obs -> infer -> execute the 50 actions, until success or the time limit."""
    task.initialize_episode(env, np.random.default_rng(seed))
    chunks = 0
    while env.tick < task.time_limit_s * CONTROL_HZ:
        chunk = expert.infer(_observe(env, task.default_instruction))
        chunks += 1
        if mid_task is not None:
            mid_task(env, chunks)
        for action in chunk.actions:
            env.step(action)
            if task.success(env):
                return True
    return False


CASES = [
    ("pick_place", ("red",), 0),
    ("pick_place", ("blue",), 1),
    ("stack", ("red", "blue"), 0),
    ("stack", ("green", "red"), 2),
    ("zone", ("blue",), 3),
    ("sort", (), 0),
]


@pytest.mark.parametrize(("name", "args", "seed"), CASES)
def test_expert_succeeds(env: TabletopEnv, expert: ScriptedExpert, name, args, seed) -> None:
    assert run_episode(env, expert, make_task(name, *args), seed)


@pytest.mark.parametrize(("name", "args"), [("pick_place", ("green",)), ("stack", ("blue", "red"))])
def test_a_slower_expert_still_succeeds_and_takes_longer(env: TabletopEnv, name, args) -> None:
    """`demos --speed 0.5`: the same task done, in about twice the sim time."""
    times = {}
    for factor in (1.0, 0.5):
        expert = ScriptedExpert(env.model, ExpertConfig().at_speed(factor))
        env.reset(3)
        assert run_episode(env, expert, make_task(name, *args), 3), factor
        times[factor] = env.time
    assert 1.6 < times[0.5] / times[1.0] < 2.4, times


def test_a_speed_out_of_range_is_refused() -> None:
    for bad in (0.0, -1.0, 5.0, float("nan")):
        with pytest.raises(ValueError, match="speed factor"):
            ExpertConfig().at_speed(bad)


def test_expert_recovers_when_the_cube_is_moved(env: TabletopEnv, expert: ScriptedExpert) -> None:
    """Knock the cube out of the hand after the grasp: the expert picks it up again."""

    def move(env: TabletopEnv, chunks: int) -> None:
        if chunks == 2:  # after the first chunk the red cube is in the gripper
            assert env.cube_pos("red")[2] > CUBE_HALF + 0.005
            env.set_cube_pose("red", np.array([0.16, 0.06, CUBE_HALF]), 0.4)

    assert run_episode(env, expert, make_task("pick_place", "red"), 0, mid_task=move)


def test_chunk_contract_and_done(env: TabletopEnv, expert: ScriptedExpert) -> None:
    task = make_task("pick_place", "green")
    assert run_episode(env, expert, task, 3)
    lo, hi = so100_limits().T
    chunk: ActionChunk | None = None
    for _ in range(4):  # after success it retreats, then says done and holds
        obs = _observe(env, "Drop the GREEN block in the box.")
        chunk = expert.infer(obs)
        assert chunk.actions.shape == (expert.chunk_size, 6)
        assert chunk.start_timestep == obs.timestep
        assert np.all(chunk.actions >= lo - 1e-6) and np.all(chunk.actions <= hi + 1e-6)
        if chunk.done:
            break
        for action in chunk.actions:
            env.step(action)
    assert chunk is not None and chunk.done
    np.testing.assert_allclose(chunk.actions, chunk.actions[:1].repeat(50, axis=0))
    assert task.success(env)


def test_expert_refuses_bad_instructions(env: TabletopEnv, expert: ScriptedExpert) -> None:
    env.reset(0)
    with pytest.raises(InstructionError, match="no purple cube"):
        expert.infer(_observe(env, "put the purple cube in the bin"))
    assert expert.name == "scripted" and expert.cameras == () and expert.needs_cubes


def _hover_off_goal(env: TabletopEnv, expert: ScriptedExpert) -> np.ndarray:
    """Stack seed 0 with the expert until it carries the red cube over the blue one at the
    carry height; then slide the blue cube 15 mm so the held cube is just off its goal,
    as a learned policy leaves it. Returns the held cube's centre [m]."""
    task = make_task("stack", "red", "blue")
    env.reset(0)
    task.initialize_episode(env, np.random.default_rng(0))
    while env.tick < task.time_limit_s * CONTROL_HZ:
        for action in expert.infer(_observe(env, task.default_instruction)).actions:
            env.step(action)
            red, blue = env.cube_pos("red"), env.cube_pos("blue")
            if np.linalg.norm(red[:2] - blue[:2]) < 0.005 and red[2] > blue[2] + 0.06:
                env.set_cube_pose("blue", blue + np.array([0.012, 0.009, 0.0]))
                mujoco.mj_forward(env.model, env.data)  # the snapshot's cube poses
                return red
    raise AssertionError("the expert never carried the red cube over the blue one")


def test_a_cube_held_just_off_its_goal_goes_down_at_once(env: TabletopEnv) -> None:
    """Held 15 mm off above the goal, the expert goes down at once (over 15 mm in its chunk's
    first 8 ticks), correcting the offset on the way, and still stacks; with `descend_tol = 0`
    it first moves over the goal and stops, level in those ticks (under 8 mm): the labels a
    learned policy hovering a few mm off its goal gets from DAgger."""
    drops = {}
    for tol in (ExpertConfig().descend_tol, 0.0):
        expert = ScriptedExpert(env.model, ExpertConfig(descend_tol=tol))
        held = _hover_off_goal(env, expert)
        actions = expert.infer(_observe(env, "stack the red cube on the blue cube")).actions
        for action in actions[:8]:
            env.step(action)
        drops[tol] = held[2] - env.cube_pos("red")[2]
        if tol > 0:
            task = make_task("stack", "red", "blue")
            for _ in range(6):
                for action in expert.infer(_observe(env, task.default_instruction)).actions:
                    env.step(action)
            assert task.success(env)
    assert drops[ExpertConfig().descend_tol] > 0.015 > 0.008 > drops[0.0], drops


def test_a_stack_carries_the_cube_without_turning_it(env: TabletopEnv) -> None:
    """On stack seed 0 the red cube sits 29 deg (mod 90) off the blue one's yaw. The expert
    carries it as it was lifted (its yaw turns under 3 deg from lift to stacked) and stacks
    it; with `align_stack_yaw` it turns it by the 29 deg instead, the wrist swing a learned
    policy could not follow."""
    task = make_task("stack", "red", "blue")
    turned = {}
    for align in (False, True):
        expert = ScriptedExpert(env.model, ExpertConfig(align_stack_yaw=align))
        env.reset(0)
        task.initialize_episode(env, np.random.default_rng(0))
        z0, lift_yaw = env.cube_pos("red")[2], None
        while env.tick < task.time_limit_s * CONTROL_HZ and not task.success(env):
            for action in expert.infer(_observe(env, task.default_instruction)).actions:
                env.step(action)
                if lift_yaw is None and env.cube_pos("red")[2] > z0 + 0.01:
                    lift_yaw = quat_yaw(env.snapshot().cubes["red"][3:])
                if task.success(env):
                    break
        assert task.success(env), f"align_stack_yaw={align}: not stacked"
        turn = quat_yaw(env.snapshot().cubes["red"][3:]) - lift_yaw
        turned[align] = abs(np.degrees(np.arctan2(np.sin(turn), np.cos(turn))))
    assert turned[False] < 3.0 and turned[True] > 15.0, turned


ASYNC_CASES = [
    ("pick_place", ("red",), 0),
    ("stack", ("red", "blue"), 1),
    ("sort", (), 0),
]


@pytest.mark.parametrize(("name", "args", "seed"), ASYNC_CASES)
def test_expert_succeeds_under_async_inference(
    env: TabletopEnv, expert: ScriptedExpert, name: str, args: tuple[str, ...], seed: int
) -> None:
    """Replanned every 15 ticks from 9-tick-old states (g = 0.7, L = 0.3 s), the expert keeps
    moving: no stall from plans that restart, and it finishes about as fast as synchronously
    (sync execution time + one latency, with a margin)."""
    from app.runtime.rollout import run_episode as rollout

    task = make_task(name, *args)
    sync = rollout(env, task, expert, seed=seed, latency_s=0.0, threshold=0.0)
    r = rollout(env, task, expert, seed=seed, latency_s=0.3, threshold=0.7)
    assert sync.success and r.success and r.idle_ticks == 0
    assert r.time_s <= 1.1 * sync.time_s + 0.3


# ---- continuing the queued actions (asynchronous inference) -------------------------------------
def test_a_queue_the_plan_agrees_with_is_continued_unchanged(
    env: TabletopEnv, expert: ScriptedExpert
) -> None:
    obs = _start(env, "sort", "sort the cubes by colour")
    plan = expert.infer(obs).actions  # (50, 6)
    chunk = expert.infer_after(obs, plan[:24])
    assert chunk.start_timestep == obs.timestep and chunk.actions.shape == (50, 6)
    np.testing.assert_allclose(chunk.actions, plan, atol=1e-9)


def test_a_queue_ahead_of_the_plan_is_continued_from_where_it_ends(
    env: TabletopEnv, expert: ScriptedExpert
) -> None:
    """The queue was planned from an older state and runs 5 ticks ahead of the new plan: the
    chunk keeps it and goes on from the plan's point where the queue ends, not 5 ticks back."""
    obs = _start(env, "sort", "sort the cubes by colour")
    plan = expert.infer(obs).actions  # (50, 6)
    chunk = expert.infer_after(obs, plan[5:25])  # (20, 6) queued
    np.testing.assert_allclose(chunk.actions[:20], plan[5:25])
    np.testing.assert_allclose(chunk.actions[20:45], plan[25:50], atol=1e-9)


def test_a_queue_the_world_contradicts_is_replaced(
    env: TabletopEnv, expert: ScriptedExpert
) -> None:
    obs = _start(env, "pick_place", "put the red cube in the bin", "red")
    elsewhere = np.tile(obs.state + np.array([30.0, -20.0, 15.0, 0.0, 40.0, 0.0]), (20, 1))
    np.testing.assert_allclose(
        expert.infer_after(obs, elsewhere).actions, expert.infer(obs).actions
    )


def test_sort_under_latency_is_as_fast_as_the_best_schedule(
    env: TabletopEnv, expert: ScriptedExpert
) -> None:
    """At L = 0.8 s (two chunks in flight per grasp) the replans continue the queue instead
    of splicing out of phase: sort finishes within 5% of the synchronous execution time plus
    one latency (it took 14.8 s against 10.7 s when chunks were merged out of phase)."""
    from app.runtime.rollout import run_episode as rollout

    task = make_task("sort")
    sync = rollout(env, task, expert, seed=0, latency_s=0.0, threshold=0.0)
    r = rollout(env, task, expert, seed=0, latency_s=0.8, threshold=0.7)
    assert sync.success and r.success and r.idle_ticks == 0
    assert r.time_s <= 1.05 * (sync.time_s + 0.8)


def test_the_app_latency_wrapper_passes_the_queue_on(
    env: TabletopEnv, expert: ScriptedExpert
) -> None:
    """The app's added-latency wrapper continues queues as the expert does (not a plain replan)."""
    from policy.runtime.latency import LatencyPolicy
    from policy.runtime.workers import ContinuingPolicy

    obs = _start(env, "sort", "sort the cubes by colour")
    plan = expert.infer(obs).actions
    slow = LatencyPolicy(expert, 0.01)
    assert isinstance(slow, ContinuingPolicy)
    np.testing.assert_allclose(
        slow.infer_after(obs, plan[5:25]).actions, expert.infer_after(obs, plan[5:25]).actions
    )
