"""`Gate`: checks every browser action against `app.classroom.roles.AccessControl`, the
per-browser rate limits (`app.classroom.rates`) and tells the browser why when it is refused.

Inputs and buttons are checked before viser changes any state: `Gate.value` and `Gate.button`
register the handle with the `InboundFilter` together with the right it needs, so a refused
value or click never reaches the shared handle (nobody else sees it, no callback runs). Actions
read the last accepted value (`Gate.read`), never a value a refused browser sent. Keys,
commands and form submits (not handle state) are checked in the callback (`Gate.on`). Events
from Python (`client_id is None`) are always allowed.
"""

from __future__ import annotations

import inspect
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final, Protocol

import viser

from app.classroom.checks import Refusal
from app.classroom.inbound import InboundFilter, PerHandle
from app.classroom.rates import RateLimited, RateLimits
from app.classroom.roles import AccessConfig, AccessControl, NotAllowed, Right, generate_passcode
from app.limits import RATE_LIMITS
from app.ui.text import plain
from policy.net import is_loopback

log = logging.getLogger(__name__)

PASSCODE_ENV: Final = "SMOLVLA_TEACHER_PASSCODE"
PASSCODE_FILE_ENV: Final = "SMOLVLA_TEACHER_PASSCODE_FILE"  # e.g. a Docker secret
REPEAT_S: Final = 3.0  # [s] a refusal notice is not repeated within this
EVERYONE: Final = None  # `Gate.value(handle, EVERYONE, ...)`: any browser may set it


class _Event(Protocol):
    client_id: int | None


def resolve_passcode(host: str, given: str | None) -> tuple[str | None, bool]:
    """The teacher passcode to use and whether it was generated: `given`, else the
    `SMOLVLA_TEACHER_PASSCODE` environment variable, else the first line of the file named by
    `SMOLVLA_TEACHER_PASSCODE_FILE`, else (off loopback only) a new one."""
    code = given or os.environ.get(PASSCODE_ENV) or None
    path = os.environ.get(PASSCODE_FILE_ENV)
    if code is None and path:
        try:
            lines = Path(path).read_text(encoding="utf-8").splitlines()
        except OSError as e:
            raise ValueError(f"{PASSCODE_FILE_ENV}={path}: {e.strerror}") from None
        code = lines[0].strip() if lines else None
        if not code:
            raise ValueError(f"{PASSCODE_FILE_ENV}={path}: the file's first line is empty")
    if code is None and not is_loopback(host):
        return generate_passcode(), True
    return code, False


class Gate:
    """Wraps GUI callbacks so that only clients with the right may run them."""

    def __init__(
        self,
        server: viser.ViserServer,
        access: AccessControl,
        inbound: InboundFilter | None = None,
        rates: RateLimits | None = None,
    ) -> None:
        """`inbound` is required unless access is open: it is what refuses a browser's value
        before the shared handle changes."""
        if inbound is None and not access.open_access:
            raise ValueError("roles need the inbound filter (InboundFilter.install(server))")
        self.server, self.access, self.inbound = server, access, inbound
        self.rates = rates or RateLimits(RATE_LIMITS)
        self.rate_refusals: Counter[str] = Counter()  # per action, for the status and benchmarks
        self._told: dict[tuple[int, str], float] = {}  # (client, text) -> when [s, monotonic]
        self._told_lock = threading.Lock()
        self._set_by_server: PerHandle[tuple[Any, float]] = PerHandle()

    @classmethod
    def open(cls, server: viser.ViserServer) -> Gate:
        """A gate that lets everything through (loopback, no passcode)."""
        return cls(server, AccessControl(AccessConfig(passcode=None, loopback=True)))

    # ---- checks ---------------------------------------------------------------------------------
    def allows(self, client_id: int | None, right: Right | None) -> bool:
        """True if `client_id` has `right` now (None: anyone); otherwise the browser is told."""
        verdict = self.verdict(client_id, right)
        if verdict is True:
            return True
        self.tell(client_id, verdict)
        return False

    def verdict(self, client_id: int | None, right: Right | None) -> bool | str:
        """True, or the reason `client_id` may not use `right` now (for `InboundFilter`)."""
        if right is None:
            return True
        try:
            self.access.require(client_id, right)
            return True
        except NotAllowed as e:
            return str(e)

    def allow_for(self, right: Right | None) -> Callable[[int, Any], bool | str]:
        """An `InboundFilter` rights check for `right` (None: every browser)."""
        return lambda client_id, handle: self.verdict(client_id, right)

    def take(self, client_id: int | None, action: str) -> bool:
        """Count one rate-limited `action` (`app.limits.RATE_LIMITS`) for the browser; False
        (and the browser is told) past its limit."""
        try:
            self.rates.take(client_id, action)
            return True
        except RateLimited as e:
            self.rate_refusals[action] += 1
            self.tell(client_id, str(e), title="Slow down")
            return False

    # ---- telling a browser ----------------------------------------------------------------------
    def tell(self, client_id: int | None, text: str, title: str = "Not allowed") -> None:
        """Notify one browser; the same text again within `REPEAT_S` is not repeated (a
        spectator typing in a shared box would otherwise get one notice per key). `text` is
        shown as text, after `app.ui.text.plain`."""
        client = self.server.get_clients().get(client_id) if client_id is not None else None
        if client is None:
            return
        now = time.monotonic()
        key = (client.client_id, text)
        with self._told_lock:
            if now - self._told.get(key, -REPEAT_S) < REPEAT_S:
                return
            self._told[key] = now
            if len(self._told) > 1000:
                self._told = {k: t for k, t in self._told.items() if now - t < REPEAT_S}
        try:
            client.add_notification(
                plain(title), plain(text), auto_close_seconds=6.0, color="yellow"
            )
        except Exception:  # the browser left meanwhile
            log.debug("notice to browser %s failed", client_id, exc_info=True)

    def rejected(self, client_id: int, handle: Any, reason: str, kind: Refusal) -> None:
        """`InboundFilter`'s `on_reject` (on viser's loop): a missing right is told as the gate
        tells it (what to do about it); a bad value names the control and says why."""
        if kind is Refusal.RIGHTS:
            self.tell(client_id, reason)
            return
        label = getattr(handle, "label", None) or getattr(handle, "name", "this control")
        self.tell(client_id, f"{label}: {reason}", title="Not accepted")

    def forget(self, client_id: int) -> None:
        """A browser left: drop its notices, rate counters and seat."""
        self.access.disconnect(client_id)
        self.rates.forget(client_id)
        with self._told_lock:
            self._told = {k: t for k, t in self._told.items() if k[0] != client_id}

    def tracked_clients(self) -> set[int]:
        """Every client id some per-client state is kept for (for leak checks)."""
        with self._told_lock:
            told = {k[0] for k in self._told}
        return told | self.rates.tracked_clients() | self.access.tracked_clients()

    # ---- wiring ---------------------------------------------------------------------------------
    def on(
        self, right: Right | None, fn: Callable[[Any], Any], *, action: str | None = None
    ) -> Callable[[Any], Any]:
        """A click / key / gizmo callback that runs `fn(event)` only if the client may (and,
        with `action`, is within that action's rate limit)."""

        def ok(event: _Event) -> bool:
            if not self.allows(event.client_id, right):
                return False
            return action is None or self.take(event.client_id, action)

        if inspect.iscoroutinefunction(fn):

            async def guarded_async(event: _Event) -> None:
                if ok(event):
                    await fn(event)

            return guarded_async

        def guarded(event: _Event) -> None:
            if ok(event):
                fn(event)

        return guarded

    def button(
        self,
        handle: viser.GuiButtonHandle,
        right: Right | None,
        fn: Callable[[Any], Any],
        *,
        action: str | None = None,
    ) -> None:
        """`handle.on_click(fn)` for a browser with `right` (None: everyone); a refused click
        is dropped by the inbound filter before viser sees it."""
        if self.inbound is not None:
            self.inbound.register(handle, allow=self.allow_for(right))
        handle.on_click(self.on(right, fn, action=action))

    def value(
        self,
        handle: Any,
        right: Right | None,
        fn: Callable[[Any], Any] = lambda _: None,
        *,
        max_len: int | None = None,
        bounds: tuple[tuple[float, float], ...] | None = None,
    ) -> Any:
        """`handle.on_update(fn)` for an input only a browser with `right` (None: everyone)
        may change; `max_len` [characters] caps a text box, `bounds` narrow a number's min/max
        (see `InboundFilter.register`). Returns `handle`."""
        if self.inbound is not None:
            self.inbound.register(
                handle, allow=self.allow_for(right), max_len=max_len, bounds=bounds
            )

        def updated(event: Any) -> None:
            if event.client_id is None:  # set from Python: the newest value for `read`
                self._set_by_server[handle] = (handle.value, time.monotonic())
            fn(event)

        handle.on_update(updated)
        return handle

    def read(self, handle: Any) -> Any:
        """The value an action should use: the newer of the last value the inbound filter
        accepted from a browser and the last one set from Python (the initial value before
        either)."""
        accepted = self.inbound.last_accepted(handle) if self.inbound is not None else None
        ours = self._set_by_server.get(handle)
        if accepted is not None and (ours is None or accepted.time_s >= ours[1]):
            return accepted.value
        return ours[0] if ours is not None else handle.value
