"""Which policies the server knows, by label, and a quick seeded evaluation of one.

The browser only ever sends a label from `policy_choices(data_dir)`; the label -> spec map
(`scripted`, `tiny`, or a checkpoint path found under the data directory) stays here on the
server. A finetune run dir is any `<data_dir>/<run>` or `<data_dir>/runs/<run>` holding
`checkpoints/last/pretrained_model/config.json`; a pretrained base (`smolvla-playground
pretrain --out <data_dir>/<name>`) is a `<data_dir>/<name>` holding `pretrain.json` and
`pretrained_model/`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from app.runtime.policies import BUILTIN, load_policy

BUILTIN_CHOICES: Final = {label: spec for spec, label in BUILTIN.items()}
RUNS_DIR: Final = "runs"


def find_checkpoints(data_dir: str | Path) -> dict[str, Path]:
    """Run label (its path under `data_dir`) -> run dir, newest first."""
    base = Path(data_dir)
    runs = [
        p.parents[2]
        for pattern in (
            "*/checkpoints/last/pretrained_model",
            f"{RUNS_DIR}/*/checkpoints/last/pretrained_model",
        )
        for p in base.glob(pattern)
        if (p / "config.json").is_file() and (p / "model.safetensors").is_file()
    ]
    runs.sort(key=lambda r: r.stat().st_mtime, reverse=True)
    return {str(r.relative_to(base)): r for r in runs}


def find_pretrained(data_dir: str | Path) -> dict[str, Path]:
    """Base label (its dir under `data_dir`) -> `pretrained_model` dir written by `pretrain`,
    newest first."""
    base = Path(data_dir)
    found = [
        p
        for p in base.glob("*/pretrained_model")
        if (p.parent / "pretrain.json").is_file()
        and (p / "config.json").is_file()
        and (p / "model.safetensors").is_file()
    ]
    found.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    return {str(p.parent.relative_to(base)): p for p in found}


def policy_choices(data_dir: str | Path) -> dict[str, str]:
    """Dropdown label -> `load_policy` spec: the built-ins, then the checkpoints."""
    found = {f"checkpoint: {k}": str(v) for k, v in find_checkpoints(data_dir).items()}
    return {**BUILTIN_CHOICES, **found}


@dataclass(frozen=True)
class QuickEval:
    """Success over `episodes` seeded episodes; times are sim seconds."""

    spec: str
    task: str
    instruction: str
    episodes: int
    successes: int
    mean_time_s: float  # over the successful episodes (nan if none)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0


def task_for_instruction(text: str) -> str:
    """The task spec (e.g. `pick_place(red)`) a dataset's instruction asks for."""
    from policy.expert.instructions import parse_instruction

    return str(parse_instruction(text))


def quick_eval(
    spec: str,
    instruction: str,
    episodes: int = 5,
    seed: int = 0,
    on_episode: Callable[[int, bool], None] | None = None,
    inference: str = "fast",
) -> QuickEval:
    """Run `spec` on the task `instruction` asks for, `episodes` seeds from `seed`, headless
    and step-locked (`app.runtime.rollout.run_episode`), on the `inference` path the app
    serves (waiting for the fast path as `eval` does) and at the async settings the policy
    recommends (its card's, else the defaults), as `eval` runs it. Blocks: call from a worker
    thread."""
    import math

    from app.runtime.rollout import run_episode
    from policy.runtime.controller import AsyncConfig, recommended_async
    from scenes.env import TabletopEnv
    from scenes.tasks import TaskSpec

    task_name = task_for_instruction(instruction)
    task = TaskSpec.parse(task_name).build()
    env = TabletopEnv()
    policy = load_policy(spec, env.model, inference=inference, wait=True)
    settings = recommended_async(policy) or AsyncConfig()  # as `eval` runs it
    times = []
    for i in range(episodes):
        r = run_episode(
            env,
            task,
            policy,
            seed=seed + i,
            instruction=instruction,
            threshold=settings.threshold,
            aggregate=settings.aggregate,
        )
        if r.success:
            times.append(r.time_s)
        if on_episode is not None:
            on_episode(i, r.success)
    mean = sum(times) / len(times) if times else math.nan
    return QuickEval(spec, task_name, instruction, episodes, len(times), mean)


__all__ = [
    "BUILTIN_CHOICES",
    "QuickEval",
    "find_checkpoints",
    "policy_choices",
    "quick_eval",
    "task_for_instruction",
]
