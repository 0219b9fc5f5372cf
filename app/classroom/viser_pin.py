"""The viser internals the classroom's adapters rely on, pinned: `check_pins(server)` raises
`InboundPinError` naming every difference from viser 1.1.1 as read.

`app.classroom.inbound.InboundFilter` replaces viser's handler entries on the websocket dispatch
tables (`WebsockMessageHandler._incoming_handlers`); `app.classroom.origin.OriginCheck` puts a
connect callback first in `WebsockServer._client_connect_cb`, where viser's `ws_handler` has
already stored the raw websockets connection (`_live_connections[client_id]`, whose `request`
holds the handshake's headers) and not yet built a `ClientHandle` or read a message. Both rely on
the version, the shape of those tables and a fingerprint of each viser function below; a change
in any of them fails loudly at install, never silently at run time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import textwrap
from collections.abc import Callable, Coroutine
from typing import Any, Final

import viser
from viser import _messages as vm
from viser._gui_api import GuiApi
from viser._scene_api import SceneApi
from viser.infra import _infra

VISER_VERSION: Final = "1.1.1"  # the version these adapters were read against and tested with

#: sha256[:16] of the source of each viser function whose behaviour the adapters rely on.
FINGERPRINTS: Final[dict[str, str]] = {
    # applies `message.updates` to the handle, broadcasts, fires update_cb
    "viser._gui_api:GuiApi._handle_gui_updates": "c67f9d7d11123ade",
    # stores the pose unchecked; drag start / end fire the phase callbacks
    "viser._scene_api:SceneApi._handle_transform_controls_updates": "f233b7df9a771d0d",
    "viser._scene_api:SceneApi._handle_transform_controls_drag_start": "746a7b726f0541b9",
    "viser._scene_api:SceneApi._handle_transform_controls_drag_end": "3c5584ac9d176cf2",
    # the `owner_scoped(client_id, message)` closure over `handler` and `self`
    "viser._scene_api:SceneApi._register_owner_scoped_handler": "7a59d149384f9f4a",
    # dispatch: every entry of `_incoming_handlers[type(message)]`, awaited if a coroutine
    "viser.infra._infra:WebsockMessageHandler._handle_incoming_message": "37f22d558f5a6980",
    # ws_handler: `_live_connections[client_id] = connection`, then the connect callbacks in
    # order (awaited if coroutines) before any message is read; each message goes to the
    # server's and the connection's dispatch
    "viser.infra._infra:WebsockServer._background_worker": "fff009ed93b2f889",
    "viser.infra._infra:_message_consumer": "ef071771f1a2bda2",
}

type _Entry = Callable[[int, Any], Coroutine[Any, Any, None]]


class InboundPinError(RuntimeError):
    """viser's internals differ from what the adapters were written against (1.1.1)."""


def _resolve(path: str) -> Any:
    module, _, attr = path.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def fingerprint(obj: Any) -> str:
    """sha256[:16] of an object's dedented source."""
    return hashlib.sha256(textwrap.dedent(inspect.getsource(obj)).encode()).hexdigest()[:16]


_FIELDS: Final[dict[type, set[str]]] = {
    vm.GuiUpdateMessage: {"uuid", "updates"},
    vm.TransformControlsUpdateMessage: {"name", "wxyz", "position", "owner"},
    vm.TransformControlsDragStartMessage: {"name", "owner"},
    vm.TransformControlsDragEndMessage: {"name", "owner"},
    vm.SetPositionMessage: {"name", "position", "owner"},
    vm.SetOrientationMessage: {"name", "wxyz", "owner"},
    vm.GuiBaseProps: {"disabled", "visible"},
    vm.GuiSliderProps: {"min", "max"},
    vm.GuiNumberProps: {"min", "max"},
    vm.GuiMultiSliderProps: {"min", "max"},
    vm.GuiVector2Props: {"min", "max"},
    vm.GuiVector3Props: {"min", "max"},
    vm.GuiDropdownProps: {"options"},
    vm.GuiButtonGroupProps: {"options"},
    vm.GuiTextProps: {"multiline"},
}


def check_pins(server: viser.ViserServer) -> None:
    """Raise `InboundPinError` listing every way viser differs from 1.1.1 as read."""
    problems: list[str] = []
    if viser.__version__ != VISER_VERSION:
        problems.append(f"viser.__version__ is {viser.__version__!r}, not {VISER_VERSION!r}")
    for path, digest in FINGERPRINTS.items():
        try:
            got = fingerprint(_resolve(path))
        except (AttributeError, ImportError, OSError, TypeError) as e:
            problems.append(f"{path} is missing or has no source ({e!r})")
            continue
        if got != digest:
            problems.append(f"{path} changed (source fingerprint {got}, pinned {digest})")
    for cls, names in _FIELDS.items():
        missing = names - {f.name for f in dataclasses.fields(cls)}
        if missing:
            problems.append(f"{cls.__name__} lacks fields {sorted(missing)}")
    ws = getattr(server, "_websock_server", None)
    if not isinstance(ws, _infra.WebsockServer):
        problems.append("ViserServer._websock_server is not an infra.WebsockServer")
    else:
        for attr, kind in (
            ("_incoming_handlers", dict),
            ("_client_connect_cb", list),
            ("_client_disconnect_cb", list),
            ("_live_connections", dict),
            ("_client_state_from_id", dict),
        ):
            if not isinstance(getattr(ws, attr, None), kind):
                problems.append(f"WebsockServer has no {attr} {kind.__name__}")
    if getattr(server.gui, "_websock_interface", None) is not ws:
        problems.append("server.gui._websock_interface is not the server's WebsockServer")
    if not isinstance(getattr(server.gui, "_gui_input_handle_from_uuid", None), dict):
        problems.append("GuiApi has no _gui_input_handle_from_uuid dict")
    for attr in ("_handle_from_transform_controls_name", "_active_transform_drag_handles"):
        if not isinstance(getattr(server.scene, attr, None), dict):
            problems.append(f"SceneApi has no {attr} dict")
    if not isinstance(getattr(server.scene, "_owner_id", None), str):
        problems.append("SceneApi has no _owner_id str")
    if not problems:
        try:
            _entries(ws, server.gui, server.scene)
        except InboundPinError as e:
            problems.append(str(e))
    if problems:
        raise InboundPinError(
            "the classroom's viser adapters were written against viser "
            f"{VISER_VERSION}; re-read viser's message handlers and re-pin: " + "; ".join(problems)
        )


_SCENE_METHODS: Final = {
    vm.TransformControlsUpdateMessage: "_handle_transform_controls_updates",
    vm.TransformControlsDragStartMessage: "_handle_transform_controls_drag_start",
    vm.TransformControlsDragEndMessage: "_handle_transform_controls_drag_end",
}


def _entries(
    iface: Any, gui: GuiApi | None = None, scene: SceneApi | None = None
) -> dict[type, tuple[Any, _Entry]]:
    """{message class: (the viser API that handles it, viser's handler entry)} on one dispatch
    table; exactly one entry per class, of the shape 1.1.1 registers, else `InboundPinError`."""
    table = iface._incoming_handlers
    out: dict[type, tuple[Any, _Entry]] = {}
    cbs = table.get(vm.GuiUpdateMessage, [])
    if len(cbs) != 1 or getattr(cbs[0], "__func__", None) is not GuiApi._handle_gui_updates:
        raise InboundPinError(
            f"GuiUpdateMessage handlers on {type(iface).__name__} are {cbs!r}, expected exactly "
            "one GuiApi._handle_gui_updates (already installed, or another handler registered?)"
        )
    if gui is not None and cbs[0].__self__ is not gui:
        raise InboundPinError("GuiUpdateMessage is handled by another GuiApi than server.gui")
    out[vm.GuiUpdateMessage] = (cbs[0].__self__, cbs[0])
    for cls, method in _SCENE_METHODS.items():
        cbs = table.get(cls, [])
        cells: dict[str, Any] = {}
        if len(cbs) == 1 and getattr(cbs[0], "__closure__", None):
            code = cbs[0].__code__
            cells = {
                n: c.cell_contents
                for n, c in zip(code.co_freevars, cbs[0].__closure__, strict=True)
            }
        handler, api = cells.get("handler"), cells.get("self")
        if (
            getattr(handler, "__func__", None) is not getattr(SceneApi, method)
            or not isinstance(api, SceneApi)
            or (scene is not None and api is not scene)
        ):
            raise InboundPinError(
                f"{cls.__name__} handlers on {type(iface).__name__} are {cbs!r}, expected one "
                f"owner_scoped closure over SceneApi.{method}"
            )
        out[cls] = (api, cbs[0])
    return out


__all__ = ["FINGERPRINTS", "VISER_VERSION", "InboundPinError", "check_pins", "fingerprint"]
