"""Policies by name, for the CLI and the UI: `load_policy(spec, model)` returns a `Policy`.

`spec` is `scripted` (the built-in IK expert), `starter` (a small SmolVLA trained by this
project, shipped with it), `tiny` (a tiny SmolVLA built offline with random weights), a local
checkpoint directory (lerobot's `pretrained_model` layout, or a training run's output
directory), or a Hugging Face Hub id such as `lerobot/smolvla_base` (online users only). With
`policy_server="HOST:PORT"`, the checkpoint is loaded and run by lerobot's own async policy
server instead of in this process.

SmolVLA runs lerobot's stock path until our fast path (`policy.smolvla.fast.accelerate`, the default
`inference="fast"` on a CPU) has warmed up in the background; `inference="stock"` keeps lerobot's
own path, and any other preset name picks that preset (see `INFERENCE_HELP`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import mujoco

from app.errors import CliError
from policy.smolvla.fast.presets import PRESETS
from policy.types import Policy

#: Names `load_policy` knows besides paths and Hub ids -> their label in the UI's lists.
BUILTIN: Final = {
    "scripted": "scripted (expert)",
    "starter": "starter (SmolVLA trained here)",
    "tiny": "tiny (random SmolVLA)",
}
#: What each built-in is, for `--help`.
BUILTIN_HELP: Final = {
    "scripted": "the scripted IK expert (privileged: reads the cube poses)",
    "starter": "a small SmolVLA trained by this project on expert demos (pick_place)",
    "tiny": "a tiny SmolVLA built offline with random weights (for trying the loop)",
}
INFERENCE_HELP: Final = (
    "SmolVLA inference path: fast (default on CPU: bf16, fused, checked within 1%% of stock), "
    "stock (lerobot's own), or a preset with a measured deviation: "
    + ", ".join(n for n in PRESETS if n not in ("fast", "stock"))
)
FAST_WAIT_S: Final = 1800.0  # [s] at most, for the fast path to warm up when asked to wait


def load_policy(
    spec: str,
    model: mujoco.MjModel,
    *,
    policy_server: str | None = None,
    trust_policy_server: bool = False,
    inference: str = "fast",
    wait: bool = False,
    say: Callable[[str], None] | None = None,
) -> Policy:
    """The policy `spec` for the scene `model`; `CliError` says what went wrong.

    The one loader of the app, the Policy panel, Quick evaluation and `eval`. `inference`:
    `stock` or a name in `PRESETS`. `wait`: block until a SmolVLA's fast path serves (or has
    failed), so that every episode of an evaluation runs the same path; `say(text)` hears
    about the wait.
    """
    if inference != "stock" and inference not in PRESETS:
        names = ", ".join(PRESETS)
        raise CliError(f"--inference {inference!r} is not one of: {names}")
    policy = _load(spec, model, policy_server, trust_policy_server, inference)
    switch = getattr(policy, "fast", None)
    if wait and switch is not None:
        if say is not None:
            say(f"warming up SmolVLA's {inference} path ...")
        switch.wait(timeout=FAST_WAIT_S)
        if say is not None:
            say(f"inference: {policy.speed_status()}")
    return policy


def _load(
    spec: str,
    model: mujoco.MjModel,
    policy_server: str | None,
    trust_policy_server: bool,
    inference: str,
) -> Policy:
    if policy_server is not None:
        if spec in BUILTIN:
            raise CliError(
                f"--policy-server runs a lerobot checkpoint; give --policy PATH or a Hub id, "
                f"not {spec!r}"
            )
        from policy.bridge.remote import LeRobotRemotePolicy

        try:
            return LeRobotRemotePolicy(policy_server, spec, trusted=trust_policy_server)
        except (ValueError, ConnectionError, RuntimeError) as e:
            raise CliError(str(e)) from None
    if spec == "scripted":
        from policy.expert.scripted import ScriptedExpert

        return ScriptedExpert(model)
    from policy.smolvla.backend import load_policy_spec
    from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch

    try:
        return load_policy_spec(spec, model, fast=None if inference == "stock" else inference)
    except (CheckpointError, CheckpointMismatch) as e:
        raise CliError(f"cannot use policy {spec!r}: {e}") from None
    except Exception as e:  # hub / file errors come in many types; report them, don't hide
        hint = " (offline? Hub ids need the internet)" if "/" in spec else ""
        raise CliError(f"cannot load policy {spec!r}{hint}: {type(e).__name__}: {e}") from None


__all__ = ["BUILTIN", "BUILTIN_HELP", "FAST_WAIT_S", "INFERENCE_HELP", "load_policy"]
