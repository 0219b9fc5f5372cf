"""`RateLimits`: at most N actions of a kind per browser per sliding minute.

Pure logic, no viser: clients are integer ids, actions are the names of
`app.limits.RATE_LIMITS` (instruction, save, export, quick_eval, finetune, diagnose,
blend, refresh). A browser's counters go when it disconnects (`forget`). Thread-safe; times from
`clock` [s].
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping

WINDOW_S = 60.0  # [s] the sliding window
#: what the browser is told it did too often, per action
PLURALS = {
    "instruction": "instructions",
    "save": "saves",
    "export": "exports",
    "quick_eval": "quick evaluations",
    "finetune": "finetune starts",
    "diagnose": "open-loop checks",
    "blend": "blends",
    "refresh": "refreshes",
}


class RateLimited(PermissionError):
    """Too many actions of one kind; the message says how long to wait."""


class RateLimits:
    def __init__(self, per_minute: Mapping[str, int], clock: Callable[[], float] = time.monotonic):
        self.per_minute = dict(per_minute)
        self._clock = clock
        self._lock = threading.Lock()
        self._times: dict[tuple[int, str], deque[float]] = {}

    def take(self, client: int | None, action: str) -> None:
        """Count one `action` by `client`, or raise `RateLimited` (nothing counted). The server
        itself (`client=None`) and actions without a limit are never limited."""
        limit = self.per_minute.get(action)
        if client is None or limit is None:
            return
        now = self._clock()
        with self._lock:
            q = self._times.setdefault((client, action), deque())
            while q and now - q[0] > WINDOW_S:
                q.popleft()
            if len(q) >= limit:
                wait = WINDOW_S - (now - q[0])
                what = PLURALS.get(action, action)
                raise RateLimited(f"At most {limit} {what} a minute; wait {wait:.0f} s.")
            q.append(now)

    def forget(self, client: int) -> None:
        """Drop a browser's counters (it disconnected)."""
        with self._lock:
            for key in [k for k in self._times if k[0] == client]:
                del self._times[key]

    def tracked_clients(self) -> set[int]:
        with self._lock:
            return {k[0] for k in self._times}


__all__ = ["RateLimited", "RateLimits"]
