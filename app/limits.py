"""Limits on what a person may type or ask for, defined once for the CLI, the UI, the gate and
the inbound filter. Lengths are [characters], rates per browser per minute unless named global.

`policy/` may not import `app/`, so `policy.data.writer` keeps its own copy of the dataset
name length (64); `tests/test_limits_hostile.py` checks that the two agree.
"""

from __future__ import annotations

from typing import Final

# ---- text -----------------------------------------------------------------------------------
INSTRUCTION_MAX_CHARS: Final = 200  # an instruction, after collapsing whitespace
TASK_MAX_CHARS: Final = 200  # a recorded episode's task text
DATASET_NAME_MAX_CHARS: Final = 64  # a dataset folder name
TEXT_INPUT_MAX_CHARS: Final = 200  # any other text box a browser may type into
ECHO_MAX_CHARS: Final = 400  # user text echoed into markdown or a notification (`app.ui.text`)

# ---- the teacher passcode -------------------------------------------------------------------
PASSCODE_MIN_CHARS: Final = 4  # a teacher passcode given by the user
PASSCODE_MAX_CHARS: Final = 64  # a passcode attempt typed in a browser
GENERATED_PASSCODE_CHARS: Final = 10  # a generated passcode (about 50 bits)
PASSCODE_ALPHABET: Final = "ABCDEFGHJKMNPQRSTUVWXYZ23456789"  # no 0/O, 1/I/L: read aloud
PASSCODE_BACKOFF_MAX_S: Final = 300.0  # [s] the longest wait after wrong passcodes (2, 4, 8 ...)
PASSCODE_GLOBAL_FAILURES_PER_MINUTE: Final = 20  # wrong passcodes from all addresses together

# ---- numbers a browser may set --------------------------------------------------------------
LATENCY_MAX_S: Final = 2.0  # [s] the added compute latency per chunk
FINETUNE_STEPS_MAX: Final = 100_000
BATCH_SIZE_MAX: Final = 256
EVAL_EPISODES_MAX: Final = 100
DIAGNOSE_HORIZON_MAX: Final = 49  # [frames] the farthest chunk step the open-loop check compares
JOG_STEP_MM: Final = (1.0, 50.0)  # [mm] the keyboard jog step
GIZMO_BOUNDS_M: Final = ((-1.0, 1.0), (-1.0, 1.0), (-0.5, 1.5))  # [m] world x, y, z of the gizmo

# ---- rates (per browser, per minute) --------------------------------------------------------
INSTRUCTIONS_PER_MINUTE: Final = 12
SAVES_PER_MINUTE: Final = 6  # "Save episode"
EXPORTS_PER_MINUTE: Final = 3  # "Export HTML replay"
EVALS_PER_MINUTE: Final = 3  # "Quick evaluation"
FINETUNES_PER_MINUTE: Final = 2  # "Start finetune"
DIAGNOSES_PER_MINUTE: Final = 3  # "Open-loop check"
BLENDS_PER_MINUTE: Final = 3  # "Blend with the starter"
REFRESHES_PER_MINUTE: Final = 20  # the "Refresh list(s)" buttons
RATE_LIMITS: Final[dict[str, int]] = {
    "instruction": INSTRUCTIONS_PER_MINUTE,
    "save": SAVES_PER_MINUTE,
    "export": EXPORTS_PER_MINUTE,
    "quick_eval": EVALS_PER_MINUTE,
    "finetune": FINETUNES_PER_MINUTE,
    "diagnose": DIAGNOSES_PER_MINUTE,
    "blend": BLENDS_PER_MINUTE,
    "refresh": REFRESHES_PER_MINUTE,
}

# ---- what browsers are sent -----------------------------------------------------------------
LOSS_PLOT_POINTS: Final = 500  # the loss plot is decimated to at most this many points
DIAGNOSE_FRAMES: Final = 120  # recorded frames the open-loop check feeds a policy and plots

__all__ = [
    "BATCH_SIZE_MAX",
    "BLENDS_PER_MINUTE",
    "DATASET_NAME_MAX_CHARS",
    "DIAGNOSES_PER_MINUTE",
    "DIAGNOSE_FRAMES",
    "DIAGNOSE_HORIZON_MAX",
    "ECHO_MAX_CHARS",
    "EVALS_PER_MINUTE",
    "EVAL_EPISODES_MAX",
    "EXPORTS_PER_MINUTE",
    "FINETUNES_PER_MINUTE",
    "FINETUNE_STEPS_MAX",
    "GENERATED_PASSCODE_CHARS",
    "GIZMO_BOUNDS_M",
    "INSTRUCTIONS_PER_MINUTE",
    "INSTRUCTION_MAX_CHARS",
    "JOG_STEP_MM",
    "LATENCY_MAX_S",
    "LOSS_PLOT_POINTS",
    "PASSCODE_ALPHABET",
    "PASSCODE_BACKOFF_MAX_S",
    "PASSCODE_GLOBAL_FAILURES_PER_MINUTE",
    "PASSCODE_MAX_CHARS",
    "PASSCODE_MIN_CHARS",
    "RATE_LIMITS",
    "REFRESHES_PER_MINUTE",
    "SAVES_PER_MINUTE",
    "TASK_MAX_CHARS",
    "TEXT_INPUT_MAX_CHARS",
]
