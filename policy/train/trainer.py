"""How a finetune talks to lerobot-train: its command line (plain, or under `accelerate
launch` for several processes) and its log lines (`step:N ... loss:X`, the periodic sim
evaluation's success rate), parsed."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Final

STEP_LINE: Final = re.compile(r"\bstep:(\d+(?:\.\d+)?)([KMBT]?)\b.*?\bloss:(\S+)")
#: lerobot-train's periodic evaluation in the sim (`--env.type=...`): its start, and the
#: aggregated result it logs (`Suite overall aggregated: {... 'pc_success': 40.0 ...}`).
EVAL_START: Final = re.compile(r"Eval policy at step (\d+)")
EVAL_RESULT: Final = re.compile(r"Suite overall aggregated: .*?'pc_success': ([0-9.eE+-]+|nan)")
ENV_TYPE: Final = "so100_tabletop"  # our lerobot env plugin (plugins/lerobot_env_so100_tabletop)
SUFFIX: Final = {"": 1, "K": 1_000, "M": 1_000_000, "B": 10**9, "T": 10**12}


def parse_step(line: str) -> tuple[int, float] | None:
    """(step, loss) from a lerobot-train metrics line, else None."""
    m = STEP_LINE.search(line)
    if m is None:
        return None
    try:
        return int(float(m.group(1)) * SUFFIX[m.group(2)]), float(m.group(3))
    except ValueError:
        return None


def exact_step(printed: int, previous: int | None, log_freq: int) -> int:
    """The step of a metrics line: lerobot prints it exactly below 1000 and rounded from then
    on (`step:2K` for 1500-2499), so past 1000 the step is the previous line's plus
    `log_freq` (one metrics line every `log_freq` steps)."""
    if printed < 1000 or previous is None:
        return printed
    return previous + log_freq


def parse_eval(line: str) -> tuple[str, float | int] | None:
    """("start", step) or ("result", success rate 0..1) from a lerobot-train eval line."""
    m = EVAL_START.search(line)
    if m is not None:
        return "start", int(m.group(1))
    m = EVAL_RESULT.search(line)
    if m is not None:
        return "result", float(m.group(1)) / 100.0
    return None


def trainer_command(num_processes: int | None = None, device: str = "cpu") -> list[str]:
    """`lerobot-train` of this interpreter's environment; with `num_processes` (1 or more)
    under `accelerate launch`, the engine lerobot uses for several GPUs (`--multi_gpu` on
    CUDA with more than one process, `--cpu` on a CPU)."""
    script = Path(sys.executable).with_name("lerobot-train")
    train = [str(script)] if script.is_file() else ["-m", "lerobot.scripts.lerobot_train"]
    if num_processes is None:
        return train if script.is_file() else [sys.executable, *train]
    launch = [sys.executable, "-m", "accelerate.commands.launch", "--num_processes",
              str(num_processes), "--num_machines", "1", "--mixed_precision", "no",
              "--dynamo_backend", "no"]  # fmt: skip
    if not device.startswith("cuda"):
        launch.append("--cpu")
    elif num_processes > 1:
        launch.append("--multi_gpu")
    return [*launch, *train]


__all__ = ["ENV_TYPE", "exact_step", "parse_eval", "parse_step", "trainer_command"]
