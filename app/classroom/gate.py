"""`Gate`: checks every browser action against `app.classroom.roles.AccessControl` and tells the
browser why when it is refused.

Viser's GUI is shared by all browsers, so a refused input must also be put back: `Gate.value`
remembers the last accepted value of an input and restores it (which every browser then sees).
A refused click or key does nothing but show the browser a notification. Events from Python
(`client_id is None`) are always allowed.
"""

from __future__ import annotations

import inspect
import logging
import os
import time
from collections.abc import Callable
from typing import Any, Final, Protocol

import viser

from app.classroom.roles import AccessConfig, AccessControl, NotAllowed, Right, generate_passcode
from policy.net import is_loopback

log = logging.getLogger(__name__)

PASSCODE_ENV: Final = "SMOLVLA_TEACHER_PASSCODE"
REPEAT_S: Final = 3.0  # [s] a refusal notice is not repeated within this


class _Event(Protocol):
    client_id: int | None


def resolve_passcode(host: str, given: str | None) -> tuple[str | None, bool]:
    """The teacher passcode to use and whether it was generated: `given`, else the
    `SMOLVLA_TEACHER_PASSCODE` environment variable, else (off loopback only) a new one."""
    code = given or os.environ.get(PASSCODE_ENV) or None
    if code is None and not is_loopback(host):
        return generate_passcode(), True
    return code, False


class Gate:
    """Wraps GUI callbacks so that only clients with the right may run them."""

    def __init__(self, server: viser.ViserServer, access: AccessControl) -> None:
        self.server, self.access = server, access
        self._told: dict[tuple[int, str], float] = {}  # (client, text) -> when [s, monotonic]

    @classmethod
    def open(cls, server: viser.ViserServer) -> Gate:
        """A gate that lets everything through (loopback, no passcode)."""
        return cls(server, AccessControl(AccessConfig(passcode=None, loopback=True)))

    def allows(self, client_id: int | None, right: Right) -> bool:
        """True if `client_id` has `right` now; otherwise the browser is told why."""
        try:
            self.access.require(client_id, right)
            return True
        except NotAllowed as e:
            self.tell(client_id, str(e))
            return False

    def tell(self, client_id: int | None, text: str, title: str = "Not allowed") -> None:
        """Notify one browser; the same text again within `REPEAT_S` is not repeated (a
        spectator typing in a shared box would otherwise get one notice per key)."""
        client = self.server.get_clients().get(client_id) if client_id is not None else None
        if client is None:
            return
        now = time.monotonic()
        key = (client.client_id, text)
        if now - self._told.get(key, -REPEAT_S) < REPEAT_S:
            return
        self._told[key] = now
        if len(self._told) > 1000:
            self._told = {k: t for k, t in self._told.items() if now - t < REPEAT_S}
        client.add_notification(title, text, auto_close_seconds=6.0, color="yellow")

    def on(self, right: Right, fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
        """A click / key / gizmo callback that runs `fn(event)` only if the client may."""
        if inspect.iscoroutinefunction(fn):

            async def guarded_async(event: _Event) -> None:
                if self.allows(event.client_id, right):
                    await fn(event)

            return guarded_async

        def guarded(event: _Event) -> None:
            if self.allows(event.client_id, right):
                fn(event)

        return guarded

    def value(self, handle: Any, right: Right, fn: Callable[[Any], Any]) -> None:
        """`handle.on_update(fn)` for a shared input: a refused change is put back."""
        last = [handle.value]

        def guarded(event: Any) -> None:
            if event.client_id is not None and not self.allows(event.client_id, right):
                handle.value = last[0]  # runs this callback again with client_id None
                return
            last[0] = handle.value
            fn(event)

        handle.on_update(guarded)
