"""One finetune at a time per machine: an `flock` on a lock file, and process-group signals.

`flock` locks belong to an open file description, so two jobs in one process exclude each
other as two processes do, and a killed holder releases its lock with its file descriptors.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
from pathlib import Path

from policy.train.data import FinetuneError


class FinetuneBusy(FinetuneError):
    """Another finetune holds the lock; one runs at a time."""


class FinetuneLock:
    """The exclusive finetune lock at `path` (created on first use)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def acquire(self, holder: str) -> None:
        """Take the lock, recording `holder`; `FinetuneBusy` names the current holder."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            who = self.path.read_text().strip() or "another process"
            raise FinetuneBusy(
                f"a finetune is already running ({who}); wait for it or cancel it first"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, holder.encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def finetune_running(lock_path: str | Path | None = None) -> str | None:
    """What holds the finetune lock (e.g. "pid 12, out DIR"), or None when free."""
    if lock_path is None:
        from policy.smolvla.offline import DEFAULT_CACHE

        lock_path = DEFAULT_CACHE / "finetune.lock"
    path = Path(lock_path)
    if not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return path.read_text().strip() or "another process"
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def signal_group(proc: subprocess.Popen[str], sig: int) -> None:
    """Send `sig` to the process group `proc` leads (started with start_new_session)."""
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass  # already gone


__all__ = ["FinetuneBusy", "FinetuneLock", "finetune_running", "signal_group"]
