"""`RefreshLoop`: call a panel's `refresh()` at a fixed rate on a daemon thread.

Panels read state (the sim's latest snapshot, the controller's status) and write GUI handles;
they never block a viser callback. A failing refresh is logged with its traceback and the loop
goes on, so one bad frame never freezes a panel for good.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class RefreshLoop:
    def __init__(self, name: str, rate_hz: float, fn: Callable[[], None]) -> None:
        """`fn()` every 1 / `rate_hz` seconds once started; `name` names the thread and the log."""
        self.name, self.period, self._fn = name, 1.0 / rate_hz, fn  # period [s]
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._halt.set()

    def _run(self) -> None:
        while not self._halt.wait(self.period):
            try:
                self._fn()
            except Exception:
                log.exception("%s: refresh failed", self.name)
