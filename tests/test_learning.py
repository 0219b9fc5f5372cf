"""A policy trained here succeeds in our sim: the tiny SmolVLA, trained from scratch with the
recipe's settings (`policy.train.recipe`) on one demonstration, then reproduces it on that
layout, scored by `eval`. A broken data path (units, cameras, normalisation, state/action
alignment) or a recipe that does not learn fails this test. Each step is the CLI a user runs,
in its own process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

STEPS = 1500  # measured at lr 1e-3: 750 and 1500 steps reproduce the demo, 500 do not
CLI = [sys.executable, "-m", "app.cli.main"]


def _cli(*args: str, timeout_s: float) -> str:
    proc = subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout_s, cwd=Path(__file__).parent
    )
    assert proc.returncode == 0, (args, proc.stderr[-3000:])
    return proc.stdout


@pytest.mark.slow
@pytest.mark.timeout(3000)  # about 5 min on a quiet 2-core CPU; several times that on a busy one
def test_the_tiny_smolvla_learns_one_demonstration(tmp_path: Path) -> None:
    demos, run = tmp_path / "one", tmp_path / "run"
    _cli("demos", "--task", "pick_place", "--episodes", "1", "--seed", "0", "--out", str(demos),
         timeout_s=600)  # fmt: skip
    _cli("finetune", "--dataset", str(demos), "--policy", "tiny", "--steps", str(STEPS),
         "--out", str(run), "--device", "cpu", timeout_s=2400)  # fmt: skip
    out = _cli("eval", "--policy", str(run), "--task", "pick_place", "--episodes", "1",
               "--seed", "0", "--inference", "stock", "--json", timeout_s=900)  # fmt: skip
    result = json.loads(out.strip().splitlines()[-1])
    assert result["successes"] == 1, result  # the demonstrated layout, closed loop in the sim
    assert result["grounding"]["right"] == 1
