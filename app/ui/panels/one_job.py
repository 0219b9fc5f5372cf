"""`OneJob`: at most one background job of a kind at a time, for a panel's button (the
open-loop check, the blend). `start(fn, *args, first=...)` runs `fn` on its own daemon thread
and returns False at once while the last one still runs; `wait(timeout_s)` blocks until none
runs (tests, shutdown). What a job raises is the job's to report: `OneJob` only frees the slot.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class OneJob:
    def __init__(self, name: str) -> None:
        self.name = name  # the worker thread's name
        self._busy = threading.Lock()

    def start(
        self, fn: Callable[..., Any], *args: Any, first: Callable[[], None] | None = None
    ) -> bool:
        """Run `fn(*args)` on a new thread, after `first()` (e.g. showing "started": before
        the job can show its own result); False (nothing started or called) while a job runs."""
        if not self._busy.acquire(blocking=False):
            return False
        try:
            if first is not None:
                first()
        except BaseException:
            self._busy.release()
            raise

        def run() -> None:
            try:
                fn(*args)
            finally:
                self._busy.release()

        threading.Thread(target=run, name=self.name, daemon=True).start()
        return True

    def wait(self, timeout_s: float) -> bool:
        """Block until no job runs; False on timeout [s]."""
        if not self._busy.acquire(timeout=timeout_s):
            return False
        self._busy.release()
        return True


__all__ = ["OneJob"]
