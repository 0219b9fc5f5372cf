"""The README's command-line synopsis lists exactly the options each subcommand's `--help` has."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from app.cli.main import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def synopsis(text: str) -> dict[str, set[str]]:
    """Subcommand -> the `--options` its lines in the README's first code block under
    "## Command line" name."""
    block = text.split("## Command line", 1)[1].split("```", 2)[1]
    found: dict[str, set[str]] = {}
    current = None
    for line in block.splitlines():
        m = re.match(r"smolvla-playground (\w+)", line)
        if m:
            current = m.group(1)
            found.setdefault(current, set())  # a subcommand may have several forms
        if current is not None:
            found[current] |= set(re.findall(r"--[a-z][a-z-]*", line))
    return found


def options() -> dict[str, set[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        name: {s for a in p._actions for s in a.option_strings if s.startswith("--")} - {"--help"}
        for name, p in sub.choices.items()
    }


def test_the_readme_synopsis_matches_the_parsers() -> None:
    assert synopsis(README.read_text(encoding="utf-8")) == options()


def test_a_missing_option_is_seen() -> None:
    """Positive control: dropping an option from the README text is a difference."""
    text = README.read_text(encoding="utf-8").replace("[--video-fps 30]", "")
    assert synopsis(text) != options()
