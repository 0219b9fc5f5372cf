"""Errors the CLI and UI show to users as one clear line."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from scenes.tasks import Task


class CliError(Exception):
    """A user error (bad argument, missing file): printed as one line, exit code 2."""


def task_and_episodes(spec: str, episodes: int) -> Task:
    """The task named by `--task` and a check that `--episodes` is positive (`CliError`)."""
    from scenes.tasks import TaskError, TaskSpec

    try:
        task = TaskSpec.parse(spec).build()
    except TaskError as e:
        raise CliError(str(e)) from None
    if episodes <= 0:
        raise CliError(f"--episodes must be a positive number, got {episodes}")
    return task
