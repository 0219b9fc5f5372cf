"""Task contract tests, parametrised over every registered task (dm_control suite style)."""

from __future__ import annotations

import numpy as np
import pytest

from scenes.env import TabletopEnv
from scenes.tabletop import BIN_POS, CUBE_HALF, GRIPPER_BODY, TCP_SITE, ZONE_POS
from scenes.tasks import TASKS, Task, TaskError, TaskSpec, get_task, make_task

#: One instance of every registered task, with arguments.
INSTANCES: dict[str, Task] = {
    "pick_place": make_task("pick_place", "red"),
    "zone": make_task("zone", "green"),
    "stack": make_task("stack", "red", "blue"),
    "sort": make_task("sort"),
}


def test_every_registered_task_is_covered() -> None:
    assert set(INSTANCES) == set(TASKS)


def _settle(env: TabletopEnv, ticks: int = 15) -> None:
    for _ in range(ticks):
        env.step()


def _solve_by_hand(env: TabletopEnv, task: Task) -> None:
    """Put the cubes where the task wants them, then let physics settle them."""
    h = CUBE_HALF
    if task.name == "pick_place":
        env.set_cube_pose(task.colors[0], np.array([*BIN_POS, 0.004 + h + 0.001]), 0.3)
    elif task.name == "zone":
        env.set_cube_pose(task.colors[0], np.array([*ZONE_POS[task.colors[0]], h + 0.0005]), 0.1)
    elif task.name == "stack":
        bottom = np.array([0.22, 0.02, h])
        env.set_cube_pose(task.bottom, bottom, 0.2)
        env.set_cube_pose(task.top, bottom + [0.002, -0.001, 2 * h + 0.001], 0.25)
    else:
        for color, xy in ZONE_POS.items():
            env.set_cube_pose(color, np.array([*xy, h + 0.0005]), 0.1)
    _settle(env)


@pytest.mark.parametrize("name", sorted(INSTANCES))
class TestContract:
    def test_named_elements_exist(self, env: TabletopEnv, name: str) -> None:
        task = INSTANCES[name]
        m = env.model
        m.site(TCP_SITE)
        m.body(GRIPPER_BODY)
        m.body("bin")
        for c in task.colors:
            m.body(f"cube_{c}")
            m.geom(f"zone_{c}")

    def test_same_seed_same_initial_state(self, env: TabletopEnv, name: str) -> None:
        task = INSTANCES[name]
        task.initialize_episode(env, np.random.default_rng(3))
        a = env.data.qpos.copy()
        task.initialize_episode(env, np.random.default_rng(4))
        b = env.data.qpos.copy()
        task.initialize_episode(env, np.random.default_rng(3))
        np.testing.assert_array_equal(env.data.qpos, a)
        assert not np.array_equal(a, b)

    def test_not_solved_at_reset(self, env: TabletopEnv, name: str) -> None:
        task = INSTANCES[name]
        for seed in range(5):
            task.initialize_episode(env, np.random.default_rng(seed))
            _settle(env, 3)
            assert not task.success(env)

    def test_solved_by_hand(self, env: TabletopEnv, name: str) -> None:
        task = INSTANCES[name]
        task.initialize_episode(env, np.random.default_rng(0))
        _solve_by_hand(env, task)
        assert task.success(env)

    def test_instructions_and_limits(self, env: TabletopEnv, name: str) -> None:
        task = INSTANCES[name]
        assert len(task.instructions()) >= 3
        assert task.default_instruction == task.instructions()[0]
        assert 5.0 <= task.time_limit_s <= 120.0
        assert TaskSpec.parse(str(task.spec)).build() == task


def test_near_misses_are_not_success(env: TabletopEnv) -> None:
    h = CUBE_HALF
    stack = INSTANCES["stack"]
    stack.initialize_episode(env, np.random.default_rng(0))
    env.set_cube_pose("blue", np.array([0.22, 0.02, h]))
    env.set_cube_pose("red", np.array([0.22, 0.02 + 0.022, h]))  # beside, not on top
    _settle(env)
    assert not stack.success(env)

    sort = INSTANCES["sort"]
    for color, xy in ZONE_POS.items():
        env.set_cube_pose(color, np.array([*xy, h]))
    env.set_cube_pose("red", np.array([*ZONE_POS["green"], 3 * h + 0.001]))  # wrong zone
    _settle(env)
    assert not sort.success(env)

    zone = INSTANCES["zone"]  # green
    env.set_cube_pose("green", np.array([*ZONE_POS["red"], h]))  # on another colour's zone
    _settle(env)
    assert not zone.success(env)

    pick = INSTANCES["pick_place"]
    env.set_cube_pose("red", np.array([BIN_POS[0], BIN_POS[1] + 0.09, h]))  # beside the bin
    _settle(env)
    assert not pick.success(env)


def test_unknown_task_says_did_you_mean() -> None:
    with pytest.raises(TaskError, match=r"did you mean 'stack'.*pick_place, sort, stack"):
        get_task("stak")
    with pytest.raises(TaskError, match="did you mean 'red'"):
        make_task("pick_place", "rde")
    with pytest.raises(TaskError, match="on itself"):
        make_task("stack", "red", "red")
    with pytest.raises(TaskError, match="bad arguments"):
        make_task("sort", "red")
