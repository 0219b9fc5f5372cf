"""Policies by name, for the CLI and the UI: `load_policy(name, model)` returns a `Policy`.

Only the built-in scripted expert for now. Learned policies (a checkpoint PATH or a Hub ID)
arrive with the SmolVLA backend, as more branches of `load_policy`.
"""

from __future__ import annotations

from typing import Final

import mujoco

from app.errors import CliError
from policy.types import Policy

#: Names `load_policy` knows, with what each is.
BUILTIN: Final = {"scripted": "the scripted IK expert (privileged: reads the cube poses)"}


def load_policy(name: str, model: mujoco.MjModel) -> Policy:
    """The policy called `name`, for the scene `model`; `CliError` says what is available."""
    if name == "scripted":
        from policy.expert import ScriptedExpert

        return ScriptedExpert(model)
    raise CliError(
        f"unknown policy {name!r}: only the built-in 'scripted' expert is available for now; "
        "learned policies (a checkpoint PATH or a Hub ID) come with the SmolVLA backend"
    )


__all__ = ["BUILTIN", "load_policy"]
