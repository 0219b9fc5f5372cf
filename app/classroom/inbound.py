"""`InboundFilter`: the one check between what a browser sends and viser's state.

viser 1.1.1 applies every property of a client's `GuiUpdateMessage` to the server-side handle
(`GuiApi._handle_gui_updates`: `setattr(handle._impl, prop, value)`), so `{"update_cb": []}`
detaches our callbacks, `{"removed": true}` kills a shared button, and NaN or 1e308 from a
slider reaches the sim. Gizmo poses (`TransformControlsUpdateMessage`) are stored unchecked too.

The filter replaces viser's handler entries for those messages on the websocket dispatch
tables (`WebsockMessageHandler._incoming_handlers`) of the server and of every connection with
wrappers that run first, on the event loop, and pass viser a clean copy of the message:
- only `value` is kept (what the stock client sends); other properties are dropped and logged
  once per client and kind;
- rights are asked before viser changes anything: `allow(client_id, handle) -> bool | str`
  (a str is the reason for a refusal), for every click, value and gizmo drag update;
- values are checked against the handle (`app.classroom.checks`).
A refused value never reaches viser: the handle is unchanged for everyone, the sender's own
display is put back, and `on_reject(client_id, handle, reason, kind)` may tell the browser
why (`kind` is the `Refusal`).
Other client -> server messages (button holds, form submits, commands, camera, scene clicks)
change no handle state and are not filtered here: the Gate checks their callbacks.

It relies on viser internals, so `install` runs `app.classroom.viser_pin.check_pins` first and
raises `InboundPinError` naming what changed. Everything here runs on viser's event loop:
`allow` and `on_reject` must not block.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import viser
from viser import _messages as vm
from viser._gui_api import GuiApi
from viser._gui_handles import GuiInputHandle, _GuiInputHandle
from viser._scene_api import SceneApi
from viser._scene_handles import TransformControlsHandle

from app.classroom.checks import (
    DEFAULT_MAX_LEN,
    HandlePolicy,
    Refusal,
    Refused,
    check_pose,
    check_value,
)
from app.classroom.viser_pin import _SCENE_METHODS, InboundPinError, _entries, _Entry, check_pins

log = logging.getLogger(__name__)

#: client -> server messages the app never needs, dropped whole: a share tunnel (viser would
#: publish this server on the internet through its share backend, at any browser's request) and
#: file uploads (viser buffers the parts in memory for the uuid of any input, not only uploads)
BLOCKED: Final = (
    vm.ShareUrlRequest,
    vm.ShareUrlDisconnect,
    vm.FileTransferStartUpload,
    vm.FileTransferPart,
)

type InboundHandle = _GuiInputHandle[Any] | TransformControlsHandle
type Allow = Callable[[int, Any], bool | str]  # (client_id, handle) -> True | False | reason
type OnReject = Callable[[int, Any, str, Refusal], None]  # (client_id, handle, reason, kind)


@dataclass(frozen=True)
class Accepted:
    """The last value the filter let through for a handle (a gizmo: (position, wxyz))."""

    value: Any
    client_id: int
    time_s: float  # [s] time.monotonic() when accepted


class PerHandle[V]:
    """A map keyed by handle identity (viser's handles are unhashable dataclasses); entries go
    when their handle is garbage-collected."""

    def __init__(self) -> None:
        self._data: dict[int, tuple[weakref.ref[Any], V]] = {}

    def __setitem__(self, handle: Any, value: V) -> None:
        key = id(handle)
        self._data[key] = (weakref.ref(handle, lambda _: self._data.pop(key, None)), value)

    def get(self, handle: Any, default: V | None = None) -> V | None:
        entry = self._data.get(id(handle))
        return entry[1] if entry is not None and entry[0]() is handle else default


_INSTALLED: weakref.WeakSet[viser.ViserServer] = weakref.WeakSet()


class InboundFilter:
    """Filters `GuiUpdateMessage` and transform-control messages before viser handles them.

    Use `InboundFilter.install(server)` right after creating the server (before browsers
    connect). `rejections` counts refusals per `Refusal` value, `passed` the messages let
    through; both are read from any thread and written on viser's event loop.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        allow: Allow | None,
        on_reject: OnReject | None,
        max_len: int,
        restore_sender: bool,
    ) -> None:
        self.server = server
        self.allow, self.on_reject = allow, on_reject
        self.max_len, self.restore_sender = max_len, restore_sender
        self.rejections: Counter[str] = Counter()
        self.passed = 0
        self._policies: PerHandle[HandlePolicy] = PerHandle()
        self._last: PerHandle[Accepted] = PerHandle()
        self._logged: set[tuple[int, str]] = set()  # (client, kind) already logged
        self._drags: set[tuple[int, str, str]] = set()  # (client, scene owner, name) accepted
        self._conns: dict[int, Any] = {}  # client id -> infra.WebsockClientConnection

    @classmethod
    def install(
        cls,
        server: viser.ViserServer,
        *,
        allow: Allow | None = None,
        on_reject: OnReject | None = None,
        max_len: int = DEFAULT_MAX_LEN,
        restore_sender: bool = True,
    ) -> InboundFilter:
        """Pin viser (`InboundPinError` if it differs), then filter the server's and every
        connection's inbound GUI and gizmo messages. `allow(client_id, handle)` is the default
        rights check (True: allowed, False or a reason str: refused); `on_reject(client_id,
        handle, reason, kind)` hears every refused value; `max_len` [characters] caps text inputs;
        `restore_sender` sends the refused client the handle's current value back."""
        if server in _INSTALLED:
            raise InboundPinError("an InboundFilter is already installed on this server")
        check_pins(server)
        self = cls(server, allow, on_reject, max_len, restore_sender)
        ws = server._websock_server
        self._wrap(ws, server.gui, server.scene)
        ws.on_client_connect(self._connected)
        ws.on_client_disconnect(self._disconnected)
        for cid, client in server.get_clients().items():  # connected before install
            if cid not in self._conns:
                self._connected(client._websock_connection)
        _INSTALLED.add(server)
        return self

    def register(
        self,
        handle: InboundHandle,
        *,
        allow: Allow | None = None,
        max_len: int | None = None,
        bounds: tuple[tuple[float, float], ...] | None = None,
        allow_markup: bool = False,
    ) -> InboundHandle:
        """Settings for one handle (see `HandlePolicy`); unregistered handles get the defaults
        derived from their type. Returns `handle`."""
        self._policies[handle] = HandlePolicy(allow, max_len, bounds, allow_markup)
        return handle

    def last_accepted(self, handle: InboundHandle) -> Accepted | None:
        """What the filter last let through for `handle` from a browser (None: nothing yet)."""
        return self._last.get(handle)

    # ---- wiring ---------------------------------------------------------------------------------
    def _wrap(self, iface: Any, gui: GuiApi | None = None, scene: SceneApi | None = None) -> None:
        # both tables see every message: the server's counts the malformed GUI ones
        primary = iface is self.server._websock_server
        wrappers = {
            vm.GuiUpdateMessage: lambda api, original: self._gui_entry(api, original, primary),
            vm.TransformControlsUpdateMessage: self._pose_entry,
            vm.TransformControlsDragStartMessage: self._drag_entry,
            vm.TransformControlsDragEndMessage: self._drag_entry,
        }
        for msg_cls, (api, original) in _entries(iface, gui, scene).items():
            iface._incoming_handlers[msg_cls][0] = wrappers[msg_cls](api, original)
        for msg_cls in BLOCKED:
            if msg_cls in iface._incoming_handlers:
                iface._incoming_handlers[msg_cls][:] = [self._blocked_entry(primary)]

    def _blocked_entry(self, primary: bool) -> _Entry:
        async def inbound_blocked(client_id: int, message: Any) -> None:
            if primary:  # a FileTransfer message reaches both tables: count it once
                self._count(client_id, Refusal.BLOCKED, type(message).__name__)

        return inbound_blocked

    def _connected(self, conn: Any) -> None:
        """infra connect callback: runs after viser built the ClientHandle (its GuiApi and
        SceneApi registered on `conn`) and before the connection's first message is read."""
        self._conns[conn.client_id] = conn
        try:
            self._wrap(conn)
        except InboundPinError:
            log.critical("inbound filter: client %s fails closed", conn.client_id, exc_info=True)
            for msg_cls in (vm.GuiUpdateMessage, *_SCENE_METHODS, *BLOCKED):
                conn._incoming_handlers.pop(msg_cls, None)

    def _disconnected(self, conn: Any) -> None:
        cid = conn.client_id
        self._conns.pop(cid, None)
        self._logged = {k for k in self._logged if k[0] != cid}
        self._drags = {k for k in self._drags if k[0] != cid}

    def _gui_entry(self, api: GuiApi, original: _Entry, primary: bool) -> _Entry:
        async def inbound_gui_update(client_id: int, message: Any) -> None:
            clean = self._filter_gui(api, client_id, message, primary)
            if clean is not None:
                await original(client_id, clean)

        return inbound_gui_update

    def _pose_entry(self, api: SceneApi, original: _Entry) -> _Entry:
        async def inbound_pose(client_id: int, message: Any) -> None:
            clean = self._filter_pose(api, client_id, message)
            if clean is not None:
                await original(client_id, clean)

        return inbound_pose

    def _drag_entry(self, api: SceneApi, original: _Entry) -> _Entry:
        async def inbound_drag(client_id: int, message: Any) -> None:
            if self._filter_drag(api, client_id, message):
                await original(client_id, message)

        return inbound_drag

    # ---- decisions ------------------------------------------------------------------------------
    def _filter_gui(self, api: GuiApi, client_id: int, message: Any, primary: bool) -> Any:
        uuid, updates = message.uuid, message.updates
        if not isinstance(uuid, str) or not isinstance(updates, dict):
            if primary:
                self._count(client_id, Refusal.MALFORMED, "uuid or updates of the wrong type")
            return None
        handle = api._gui_input_handle_from_uuid.get(uuid)
        if handle is None or handle._impl.removed:
            return None  # another scope's input, or gone: viser ignores it too
        extra = [k for k in updates if k != "value"]
        if extra:
            self._count(client_id, Refusal.PROP, f"dropped properties {extra[:5]!r:.120}")
        if "value" not in updates:
            return None  # nothing left; viser would still fire a button's on_click
        try:
            props = handle._impl.props
            if getattr(props, "disabled", False) or not getattr(props, "visible", True):
                raise Refused(Refusal.DISABLED, "this control is disabled")
            policy = self._policy(handle)
            self._check_rights(client_id, handle, policy)
            value = check_value(handle, updates["value"], policy, self.max_len)
        except Refused as r:
            self._refuse(client_id, handle, r)
            self._restore_gui(client_id, handle)
            return None
        self._accept(handle, value, client_id)
        return vm.GuiUpdateMessage(uuid, {"value": value})

    def _filter_pose(self, api: SceneApi, client_id: int, message: Any) -> Any:
        handle = self._gizmo(api, client_id, message, active=True)
        if handle is None:
            return None
        try:
            policy = self._policy(handle)
            self._check_rights(client_id, handle, policy)
            position, wxyz = check_pose(message.position, message.wxyz, policy)
        except Refused as r:
            self._refuse(client_id, handle, r)
            self._restore_pose(client_id, api, handle)
            return None
        self._accept(handle, (position, wxyz), client_id)
        return vm.TransformControlsUpdateMessage(
            name=message.name, wxyz=wxyz, position=position, owner=message.owner
        )

    def _filter_drag(self, api: SceneApi, client_id: int, message: Any) -> bool:
        start = isinstance(message, vm.TransformControlsDragStartMessage)
        handle = self._gizmo(api, client_id, message, active=not start)
        if handle is None:
            return False
        key = (client_id, api._owner_id, message.name)
        if not start:
            if key in self._drags:
                self._drags.discard(key)
                return True
            self._count(client_id, Refusal.SEQUENCE, "drag end without an accepted start")
            return False
        try:
            self._check_rights(client_id, handle, self._policy(handle))
        except Refused as r:
            self._refuse(client_id, handle, r)
            return False
        self._drags.add(key)
        self.passed += 1
        return True

    def _gizmo(self, api: SceneApi, client_id: int, message: Any, active: bool) -> Any:
        """The gizmo a transform-control message targets in this scope, as viser looks it up
        (`active`: in-flight drags first); a hidden gizmo is refused except for a drag end."""
        if message.owner != api._owner_id:
            return None  # the other scope's message: viser's owner_scoped ignores it too
        name = message.name
        if not isinstance(name, str):
            self._count(client_id, Refusal.MALFORMED, "gizmo name of the wrong type")
            return None
        handle = api._active_transform_drag_handles.get((client_id, name)) if active else None
        handle = handle or api._handle_from_transform_controls_name.get(name)
        ending = isinstance(message, vm.TransformControlsDragEndMessage)
        if handle is not None and not handle._impl.visible and not ending:
            self._refuse(client_id, handle, Refused(Refusal.DISABLED, "this gizmo is hidden"))
            return None
        return handle

    def _policy(self, handle: Any) -> HandlePolicy:
        return self._policies.get(handle) or HandlePolicy()

    def _check_rights(self, client_id: int, handle: Any, policy: HandlePolicy) -> None:
        allow = policy.allow or self.allow
        if allow is None:
            return
        try:
            verdict = allow(client_id, handle)
        except Exception:  # fail closed, reported
            log.exception("inbound filter: allow() raised for client %s", client_id)
            verdict = "internal error while checking rights"
        if isinstance(verdict, str) or not verdict:
            reason = verdict if isinstance(verdict, str) and verdict else "not allowed"
            raise Refused(Refusal.RIGHTS, reason)

    def _accept(self, handle: Any, value: Any, client_id: int) -> None:
        self._last[handle] = Accepted(value, client_id, time.monotonic())
        self.passed += 1

    def _count(self, client_id: int, kind: Refusal, detail: str) -> None:
        self.rejections[kind.value] += 1
        if (client_id, kind.value) not in self._logged:
            self._logged.add((client_id, kind.value))
            log.warning(
                "inbound: client %s: %s (%s); further %r refusals from it are only counted",
                client_id,
                kind.value,
                detail,
                kind.value,
            )

    def _refuse(self, client_id: int, handle: Any, r: Refused) -> None:
        label = getattr(handle, "label", None) or getattr(handle, "name", "?")
        self._count(client_id, r.kind, f"{label!r:.60}: {r.reason}")
        if self.on_reject is not None:
            try:
                self.on_reject(client_id, handle, r.reason, r.kind)
            except Exception:
                log.exception("inbound filter: on_reject raised for client %s", client_id)

    def _restore_gui(self, client_id: int, handle: Any) -> None:
        """Put the sender's own display back (the stock client shows its value at once)."""
        conn = self._conns.get(client_id)
        # GuiInputHandle: the inputs whose value the stock client shows at once (not buttons,
        # button groups, uploads or progress bars)
        if self.restore_sender and conn is not None and isinstance(handle, GuiInputHandle):
            conn.queue_message(vm.GuiUpdateMessage(handle._impl.uuid, {"value": handle.value}))

    def _restore_pose(self, client_id: int, api: SceneApi, handle: Any) -> None:
        conn = self._conns.get(client_id)
        if not self.restore_sender or conn is None:
            return
        impl = handle._impl
        for msg in (
            vm.SetPositionMessage(impl.name, tuple(map(float, impl.position))),  # type: ignore
            vm.SetOrientationMessage(impl.name, tuple(map(float, impl.wxyz))),  # type: ignore
        ):
            msg.owner = api._owner_id
            conn.queue_message(msg)


__all__ = [
    "Accepted",
    "HandlePolicy",
    "InboundFilter",
    "InboundPinError",
    "PerHandle",
    "Refusal",
    "Refused",
    "check_pose",
    "check_value",
]
