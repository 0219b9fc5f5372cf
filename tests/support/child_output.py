"""A child process's stdout in tests: its lines up to a marker line, with a time bound."""

from __future__ import annotations

import subprocess
import threading


def lines_until(child: subprocess.Popen, marker: str, timeout_s: float) -> list[str]:
    """`child`'s stdout lines (stripped) up to and including the first that starts with
    `marker`. Read on a daemon thread, so a child that never prints it fails the test after
    `timeout_s` [s] (or when it exits) instead of hanging; the message shows what it printed."""
    assert child.stdout is not None, "start the child with stdout=subprocess.PIPE, text=True"
    lines: list[str] = []

    def read() -> None:
        for line in child.stdout:
            lines.append(line.strip())
            if line.startswith(marker):
                return

    reader = threading.Thread(target=read, name="child-stdout", daemon=True)
    reader.start()
    reader.join(timeout_s)
    assert lines and lines[-1].startswith(marker), (
        f"no line starting {marker!r} within {timeout_s} s "
        f"(child exit code {child.poll()}): {lines}"
    )
    return lines
