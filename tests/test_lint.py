"""The house style is checked where every change is: `ruff check` and `ruff format --check` over
the repository (pyproject's `[tool.ruff]`, files git ignores skipped), so a long line or an
unsorted import fails the README's test command and CI, not a later reviewer."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ruff(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args],
        cwd=ROOT,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_ruff_finds_what_it_is_configured_to_find() -> None:
    """The check below is only worth something if ruff runs with our rules: a line over 100
    characters and an unused import are both reported."""
    bad = "import os\n" + "x = " + "1 + " * 40 + "1\n"
    r = _ruff("check", "--stdin-filename", "policy/_lint_probe.py", "-", stdin=bad)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "E501" in r.stdout and "F401" in r.stdout, r.stdout


def test_the_repository_is_ruff_clean() -> None:
    r = _ruff("check", ".")
    assert r.returncode == 0, f"ruff check . found problems:\n{r.stdout}{r.stderr}"


def test_the_repository_is_ruff_formatted() -> None:
    r = _ruff("format", "--check", ".")
    assert r.returncode == 0, f"ruff format --check . would reformat:\n{r.stdout}{r.stderr}"
