"""Policies by name, for the CLI and the UI: `load_policy(spec, model)` returns a `Policy`.

`spec` is `scripted` (the built-in IK expert), `tiny` (a tiny SmolVLA built offline with random
weights, for classrooms without weights), a local checkpoint directory (lerobot's
`pretrained_model` layout, or a training run's output directory), or a Hugging Face Hub id such
as `lerobot/smolvla_base` (online users only). With `policy_server="HOST:PORT"`, the checkpoint
is loaded and run by lerobot's own async policy server instead of in this process.

SmolVLA runs lerobot's stock path until our fast path (`policy.smolvla.fast.accelerate`, the default
`inference="fast"` on a CPU) has warmed up in the background; `inference="stock"` keeps lerobot's
own path, and any other preset name picks that preset (see `INFERENCE_HELP`).
"""

from __future__ import annotations

from typing import Final

import mujoco

from app.errors import CliError
from policy.types import Policy

#: Names `load_policy` knows besides paths and Hub ids.
BUILTIN: Final = {
    "scripted": "the scripted IK expert (privileged: reads the cube poses)",
    "tiny": "a tiny SmolVLA built offline with random weights (for trying the loop)",
}
INFERENCE_HELP: Final = (
    "SmolVLA inference path: fast (default on CPU: bf16, fused, checked within 1%% of stock), "
    "stock (lerobot's own), or a preset with a measured deviation: fast-5steps, fast-3steps, "
    "fast-384, fast-256, fast-1thread, fast-2threads, fast-v1"
)


def load_policy(
    spec: str,
    model: mujoco.MjModel,
    *,
    policy_server: str | None = None,
    trust_policy_server: bool = False,
    inference: str = "fast",
) -> Policy:
    """The policy `spec` for the scene `model`; `CliError` says what went wrong."""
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

    fast = None if inference == "stock" else inference
    from policy.smolvla.fast.accelerate import PRESETS

    if fast is not None and fast not in PRESETS:
        names = ", ".join(PRESETS)
        raise CliError(f"--inference {inference!r} is not one of: {names}")
    try:
        return load_policy_spec(spec, model, fast=fast)
    except (CheckpointError, CheckpointMismatch) as e:
        raise CliError(f"cannot use policy {spec!r}: {e}") from None
    except Exception as e:  # hub / file errors come in many types; report them, don't hide
        hint = " (offline? Hub ids need the internet)" if "/" in spec else ""
        raise CliError(f"cannot load policy {spec!r}{hint}: {type(e).__name__}: {e}") from None


__all__ = ["BUILTIN", "load_policy"]
