"""Limits on what a person may type or ask for, defined once for the CLI, the UI and the gate."""

from __future__ import annotations

from typing import Final

INSTRUCTION_MAX_CHARS: Final = 200  # [characters] an instruction, after collapsing whitespace
TASK_MAX_CHARS: Final = 200  # [characters] a recorded episode's task text
DATASET_NAME_MAX_CHARS: Final = 64  # [characters] a dataset folder name
PASSCODE_MIN_CHARS: Final = 4  # [characters] a teacher passcode given by the user
PASSCODE_MAX_CHARS: Final = 64  # [characters] a passcode attempt typed in a browser
INSTRUCTIONS_PER_MINUTE: Final = 12  # per browser

__all__ = [
    "DATASET_NAME_MAX_CHARS",
    "INSTRUCTIONS_PER_MINUTE",
    "INSTRUCTION_MAX_CHARS",
    "PASSCODE_MAX_CHARS",
    "PASSCODE_MIN_CHARS",
    "TASK_MAX_CHARS",
]
