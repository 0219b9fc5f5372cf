"""Tabletop tasks with ground truth: a registry by name, episode initialisation, success.

A task is a frozen dataclass of its objects (cube colours). It places the cubes at the start
of an episode (`initialize_episode(env, rng)`, reproducible from the generator), judges
success from the sim state (`success(env)`), and knows how people ask for it
(`instructions()`). `TaskSpec` is the value object the UI, the CLI and the instruction parser
pass around: a name plus arguments, written as ``pick_place(red)``, ``zone(red)``,
``stack(red,blue)`` or ``sort``. Lengths are [m], times [s].
"""

from __future__ import annotations

import difflib
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import ClassVar, Final

import mujoco
import numpy as np

from scenes.env import TabletopEnv, sample_cube_xy
from scenes.tabletop import (
    ARM_PREFIX,
    BIN_INNER_HALF,
    BIN_POS,
    BIN_WALL_HEIGHT,
    CUBE_COLORS,
    CUBE_HALF,
    ZONE_HALF,
    ZONE_POS,
)

CubePoses = Mapping[str, np.ndarray]  # colour -> (7,) pos [m] + quat wxyz

#: How still a cube must be to count as resting [m/s].
REST_SPEED: Final = 0.03
#: Slack on heights when judging "resting on" [m].
Z_TOL: Final = 0.004


class TaskError(ValueError):
    """An unknown task name or bad task arguments; the message lists the valid ones."""


@dataclass(frozen=True)
class TaskSpec:
    """A task by name and arguments, e.g. ``TaskSpec("stack", ("red", "blue"))``."""

    name: str
    args: tuple[str, ...] = ()

    def __str__(self) -> str:
        return f"{self.name}({','.join(self.args)})" if self.args else self.name

    @classmethod
    def parse(cls, text: str) -> TaskSpec:
        """``"stack(red, blue)"`` / ``"sort"`` -> `TaskSpec`. Validates against the registry."""
        m = re.fullmatch(r"\s*([a-z_]+)\s*(?:\(([^()]*)\))?\s*", text)
        if m is None:
            raise TaskError(f"cannot read task spec {text!r}; write e.g. 'stack(red,blue)'")
        args = tuple(a.strip() for a in (m.group(2) or "").split(",") if a.strip())
        spec = cls(m.group(1), args)
        spec.build()  # validate
        return spec

    def build(self) -> Task:
        """The task this spec names (raises `TaskError` with alternatives)."""
        return make_task(self.name, *self.args)


def _check_color(color: str) -> None:
    if color not in CUBE_COLORS:
        hint = difflib.get_close_matches(color, CUBE_COLORS, n=1)
        dym = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise TaskError(f"no {color!r} cube{dym}; the cubes are {', '.join(CUBE_COLORS)}")


def _yaw(quat: np.ndarray) -> float:
    """Yaw [rad] of a wxyz quaternion about world z."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def cube_poses(env: TabletopEnv) -> dict[str, np.ndarray]:
    """colour -> (7,) pos [m] + quat wxyz, copied from the env's current state."""
    m, d = env.model, env.data
    out = {}
    for c in CUBE_COLORS:
        b = m.body(f"cube_{c}").id
        out[c] = np.concatenate([d.xpos[b], d.xquat[b]])
    return out


def cube_at_rest(env: TabletopEnv, color: str) -> bool:
    """The cube is still (below `REST_SPEED`) and touches no part of the arm."""
    m, d = env.model, env.data
    body = m.body(f"cube_{color}").id
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
    if np.linalg.norm(vel[3:]) > REST_SPEED:
        return False
    for i in range(d.ncon):
        b1 = m.geom_bodyid[d.contact[i].geom1]
        b2 = m.geom_bodyid[d.contact[i].geom2]
        if body in (b1, b2):
            other = b2 if b1 == body else b1
            if m.body(other).name.startswith(ARM_PREFIX):
                return False
    return True


class Task(ABC):
    """What every task offers. Subclasses are frozen dataclasses of their cube colours."""

    name: ClassVar[str]
    time_limit_s: ClassVar[float]  # [s] sim time allowed per episode

    @property
    @abstractmethod
    def spec(self) -> TaskSpec: ...

    @property
    @abstractmethod
    def colors(self) -> tuple[str, ...]:
        """The cubes the task is about, in the order the expert handles them."""

    @abstractmethod
    def instructions(self) -> tuple[str, ...]:
        """Ways to ask for this task in words; the first is `default_instruction`."""

    @abstractmethod
    def placed(self, color: str, cubes: CubePoses) -> bool:
        """Cube `color` sits where the task wants it (judged from poses alone)."""

    @property
    def default_instruction(self) -> str:
        return self.instructions()[0]

    def solved(self, cubes: CubePoses) -> bool:
        """All of the task's cubes are placed (poses only: no contact or velocity check)."""
        return all(self.placed(c, cubes) for c in self.colors)

    def success(self, env: TabletopEnv) -> bool:
        """Solved, and every task cube is resting (still, released by the gripper)."""
        return self.solved(cube_poses(env)) and all(cube_at_rest(env, c) for c in self.colors)

    def initialize_episode(self, env: TabletopEnv, rng: np.random.Generator) -> None:
        """Reset `env` with every cube placed at random (from `rng`) in the start region."""
        cube_xy = sample_cube_xy(rng, CUBE_COLORS)
        env.reset(int(rng.integers(2**31 - 1)), cube_xy)


@dataclass(frozen=True)
class _OneCube(Task):
    """A task about one cube, named by its colour: ``name(color)``."""

    color: str = "red"

    def __post_init__(self) -> None:
        _check_color(self.color)

    @property
    def spec(self) -> TaskSpec:
        return TaskSpec(self.name, (self.color,))

    @property
    def colors(self) -> tuple[str, ...]:
        return (self.color,)


@dataclass(frozen=True)
class PickPlace(_OneCube):
    """Put one cube into the bin: its centre inside the walls, the cube below the rim."""

    name: ClassVar[str] = "pick_place"
    time_limit_s: ClassVar[float] = 20.0

    def instructions(self) -> tuple[str, ...]:
        c = self.color
        return (
            f"put the {c} cube in the bin",
            f"place the {c} block into the box",
            f"pick up the {c} cube and drop it in the basket",
            f"move the {c} cube into the container",
        )

    def placed(self, color: str, cubes: CubePoses) -> bool:
        p = cubes[color][:3]
        inside = np.all(np.abs(p[:2] - np.asarray(BIN_POS)) < BIN_INNER_HALF)
        return bool(inside and p[2] + CUBE_HALF < BIN_WALL_HEIGHT + Z_TOL)


@dataclass(frozen=True)
class Stack(Task):
    """Stack `top` on `bottom`: resting on its top face, centres aligned in xy."""

    top: str = "red"
    bottom: str = "blue"
    name: ClassVar[str] = "stack"
    time_limit_s: ClassVar[float] = 20.0
    xy_tol: ClassVar[float] = 0.01  # [m] centre offset allowed

    def __post_init__(self) -> None:
        _check_color(self.top)
        _check_color(self.bottom)
        if self.top == self.bottom:
            raise TaskError(f"cannot stack the {self.top} cube on itself; name two colours")

    @property
    def spec(self) -> TaskSpec:
        return TaskSpec(self.name, (self.top, self.bottom))

    @property
    def colors(self) -> tuple[str, ...]:
        return (self.top,)

    def instructions(self) -> tuple[str, ...]:
        t, b = self.top, self.bottom
        return (
            f"stack the {t} cube on the {b} cube",
            f"put the {t} block on top of the {b} block",
            f"place the {t} cube onto the {b} one",
            f"stack {t} on {b}",
        )

    def placed(self, color: str, cubes: CubePoses) -> bool:
        top, bottom = cubes[self.top][:3], cubes[self.bottom][:3]
        bottom_on_table = abs(bottom[2] - CUBE_HALF) < Z_TOL
        on_face = abs(top[2] - bottom[2] - 2 * CUBE_HALF) < Z_TOL
        aligned = np.linalg.norm(top[:2] - bottom[:2]) < self.xy_tol
        return bool(bottom_on_table and on_face and aligned)

    def success(self, env: TabletopEnv) -> bool:
        return super().success(env) and cube_at_rest(env, self.bottom)


def in_zone(color: str, cubes: CubePoses) -> bool:
    """Cube `color` rests on the table inside the zone of its colour (centre within it)."""
    p = cubes[color][:3]
    inside = np.all(np.abs(p[:2] - np.asarray(ZONE_POS[color])) < ZONE_HALF)
    return bool(inside and abs(p[2] - CUBE_HALF) < Z_TOL)


@dataclass(frozen=True)
class Zone(_OneCube):
    """Put one cube on the zone of its colour: a fixed place on the table, like the bin, that
    the starter policy was never shown (what `sort` does for every cube, for one)."""

    name: ClassVar[str] = "zone"
    time_limit_s: ClassVar[float] = 20.0

    def instructions(self) -> tuple[str, ...]:
        c = self.color
        return (
            f"put the {c} cube on the {c} zone",
            f"place the {c} block on its zone",
            f"move the {c} cube onto the {c} square",
            f"put the {c} cube in its zone",
        )

    def placed(self, color: str, cubes: CubePoses) -> bool:
        return in_zone(color, cubes)


@dataclass(frozen=True)
class Sort(Task):
    """Put each cube in the zone of its colour: centre within the zone, resting on the table."""

    name: ClassVar[str] = "sort"
    time_limit_s: ClassVar[float] = 45.0

    @property
    def spec(self) -> TaskSpec:
        return TaskSpec(self.name)

    @property
    def colors(self) -> tuple[str, ...]:
        return CUBE_COLORS

    def instructions(self) -> tuple[str, ...]:
        return (
            "put each cube in the zone of its colour",
            "sort the cubes by colour",
            "place every block on the matching coloured zone",
            "sort the blocks into their zones",
        )

    def placed(self, color: str, cubes: CubePoses) -> bool:
        return in_zone(color, cubes)


#: Name -> task class; call with the task's colour arguments.
TASKS: Final[dict[str, Callable[..., Task]]] = {
    PickPlace.name: PickPlace,
    Zone.name: Zone,
    Stack.name: Stack,
    Sort.name: Sort,
}


def get_task(name: str) -> Callable[..., Task]:
    """The task class registered as `name`; `TaskError` says "did you mean" and lists all."""
    try:
        return TASKS[name]
    except KeyError:
        hint = difflib.get_close_matches(name, TASKS, n=1)
        dym = f"did you mean {hint[0]!r}? " if hint else ""
        raise TaskError(
            f"unknown task {name!r}; {dym}valid tasks: {', '.join(sorted(TASKS))}"
        ) from None


def make_task(name: str, *args: str) -> Task:
    """`get_task(name)(*args)`, with argument errors reported as `TaskError`."""
    cls = get_task(name)
    try:
        return cls(*args)
    except TypeError as e:
        raise TaskError(f"bad arguments {args!r} for task {name!r}: {e}") from None


__all__ = [
    "TASKS",
    "CubePoses",
    "PickPlace",
    "Sort",
    "Stack",
    "Task",
    "TaskError",
    "TaskSpec",
    "Zone",
    "in_zone",
    "cube_at_rest",
    "cube_poses",
    "get_task",
    "make_task",
]
