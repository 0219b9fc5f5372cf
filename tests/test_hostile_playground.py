"""The real Playground against hostile browsers over viser's own websocket protocol.

One hostile browser is a spectator, another has unlocked the teacher role with the passcode
(through its own Control folder, as a person would): between them every input gets NaN, inf,
1e308, wrong types, properties a stock client never sends (`update_cb`, `removed`, ...), markup
and oversized text, every button is flooded, and a few messages viser would act on (share
tunnel, uploads, garbage frames) are sent. Afterwards the server is up, the sim still ticks,
the shared state is what it was, no browser was sent the markup, what was kept for the hostile
browsers is freed when they go, and an honest driver still drives. (What reaches the sim by
other paths: `tests/test_sim_survives.py`.)"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from viser._gui_handles import (
    GuiButtonHandle,
    GuiCheckboxHandle,
    GuiDropdownHandle,
    GuiNumberHandle,
    GuiSliderHandle,
    GuiTextHandle,
)

from app.classroom.roles import Role
from app.ui.panels.teleop import GIZMO
from app.ui.playground import Playground
from tests.support.wire_client import WireClient, strings, wait_for

PASSCODE = "4321-hostile"
NAN, INF = float("nan"), float("inf")
MARKUP = (
    "<img src=x onerror=alert(1)>",
    "<style>body{display:none}</style>",
    "**pwn** [x](http://e.vil)",
)
MARKERS = ("onerror=alert", "<style>body", "<img src=x")  # raw markup no browser may be sent
BAD_NUMBERS = (NAN, INF, -INF, 1e308, -1e308, 2**64 - 1, -(2**63), "7", None, [1, 2], True)
BAD_PROPS = (
    {"update_cb": []},
    {"removed": True},
    {"visible": False},
    {"disabled": True},
    {"options": ["evil"]},
    {"sync_cb": None},
    {"_impl": None, "props": {}},
    {"min": -1e9, "max": 1e9},
    {"label": "<img src=x onerror=alert(1)>"},
)


def connect(app: Playground, **kw: Any) -> tuple[WireClient, int]:
    before = set(app.server.get_clients())
    client = WireClient(app.port, **kw)
    new = wait_for(lambda: set(app.server.get_clients()) - before, "the browser to connect", 60)
    (cid,) = new
    wait_for(lambda: cid in app.control._views, "its Control folder", 30)
    return client, cid


def own(app: Playground, cid: int, label: str) -> Any:
    """A browser's own Control-folder input by label."""
    handles = app.server.get_clients()[cid].gui._gui_input_handle_from_uuid.values()
    return next(h for h in handles if h.label == label)


def label(h: Any) -> str:
    return getattr(h, "label", None) or type(h).__name__


def shared(app: Playground) -> dict[str, Any]:
    """The shared GUI inputs by uuid (the Finetune datasets' checkboxes included)."""
    return dict(app.server.gui._gui_input_handle_from_uuid)


def by_label(app: Playground, text: str) -> Any:
    return next(h for h in shared(app).values() if label(h) == text)


def blocked_sync(app: Playground, client: WireClient) -> None:
    """Wait until everything `client` sent so far was handled: one connection's messages are
    dispatched in order, and a share request is the last, counted as blocked."""
    n = app.inbound.rejections["blocked"]
    client.send({"type": "ShareUrlRequest"})
    wait_for(lambda: app.inbound.rejections["blocked"] > n, "the hostile batch to be handled", 60)


def state(app: Playground) -> dict[str, Any]:
    """What every browser shares: each input's value, callbacks, liveness and props; the
    scene, the seat, the runtime settings, the data directory."""
    out: dict[str, Any] = {}
    for uuid, h in shared(app).items():
        impl = h._impl
        props = impl.props
        out[f"{label(h)} {uuid}"] = (
            None if isinstance(h, GuiButtonHandle) else repr(impl.value),  # a click sets True
            len(impl.update_cb),
            impl.removed,
            getattr(props, "visible", None),
            getattr(props, "disabled", None),
            getattr(props, "options", None),
            getattr(props, "min", None),
            getattr(props, "max", None),
        )
    ctrl = app.runtime.controller.config
    out["gizmo callbacks"] = len(app.teleop_panel.gizmo._impl_aux.update_cb)
    out["drags"] = app.teleop_panel.drags
    out["seed"] = app.env.seed
    out["paused"] = app.sim.stats().paused
    out["sim driver"] = type(app.sim.driver).__name__
    out["seat"] = app.access.driver
    out["runtime"] = (app.runtime.status().state, app.runtime.status().instruction)
    out["threshold, aggregate"] = (ctrl.threshold, ctrl.aggregate)
    out["latency"] = app.runtime.latency_s
    out["recorder"] = app.recorder.state
    out["finetune job"] = app.finetune_panel.job
    data = app.config.data_dir
    out["data dir"] = (
        sorted(str(p.relative_to(data)) for p in data.rglob("*")) if data.exists() else []
    )
    return out


def attack_values(client: WireClient, handles: dict[str, Any], flood_clicks: bool) -> None:
    """Every kind of bad value and property on every input in `handles`."""
    for h in handles.values():
        uuid = h._impl.uuid
        for props in BAD_PROPS:
            client.gui(uuid, **props)
        client.gui(uuid, value=NAN, update_cb=[])
        if isinstance(h, GuiSliderHandle | GuiNumberHandle):
            for bad in BAD_NUMBERS:
                client.gui(uuid, value=bad)
            client.gui(uuid, value=h._impl.props.max + 1.0)
        elif isinstance(h, GuiTextHandle):
            for bad in (*MARKUP[:2], "x" * 5000, "a\x00b", "\u202eevil", 7, None):
                client.gui(uuid, value=bad)
        elif isinstance(h, GuiDropdownHandle):
            for bad in ("not an option", MARKUP[0], 3, None):
                client.gui(uuid, value=bad)
        elif isinstance(h, GuiCheckboxHandle):
            for bad in (1, "true", None, NAN):
                client.gui(uuid, value=bad)
        elif isinstance(h, GuiButtonHandle):
            for bad in (False, "yes", 1, None):
                client.gui(uuid, value=bad)
            for _ in range(30 if flood_clicks else 0):
                client.gui(uuid, value=True)


def attack_messages(client: WireClient, app: Playground, actions: bool) -> None:
    """Bad gizmo poses, uploads, share tunnel and malformed messages; with `actions` also a
    drag start, form submits and command (hotkey) floods (for a browser without the right)."""
    if actions:
        client.gizmo("DragStart", GIZMO)
    for pos, q in (
        ([NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
        ([1e308, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
        ([0.2, 0.0, 0.2], [0.0, 0.0, 0.0, 0.0]),
        ([0.2, 0.0, 0.2], [INF, 0.0, 0.0, 0.0]),
        ([5.0, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0]),  # outside GIZMO_BOUNDS_M
    ):
        client.gizmo("Update", GIZMO, position=pos, wxyz=q)
    client.gizmo("DragEnd", GIZMO)
    client.gizmo("Update", "/no/such/gizmo", position=[0, 0, 0], wxyz=[1, 0, 0, 0])
    forms = [
        u
        for u, f in app.server.gui._container_handle_from_uuid.items()
        if "Form" in type(f).__name__
    ]
    for uuid in forms if actions else ():
        client.send({"type": "GuiFormSubmitMessage", "uuid": uuid})
    for cmd in app.server.gui._command_handle_from_uuid.values() if actions else ():
        for _ in range(10):
            client.send({"type": "CommandTriggerMessage", "uuid": cmd._impl.uuid})
    slider = app.panel.g_slider._impl.uuid
    client.send(
        {
            "type": "FileTransferStartUpload",
            "source_component_uuid": slider,
            "transfer_uuid": "t1",
            "filename": "<img src=x onerror=alert(1)>.bin",
            "mime_type": "text/html",
            "part_count": 1,
            "size_bytes": 10**9,
        }
    )
    client.send({"type": "ShareUrlDisconnect"})
    client.send({"type": "GuiUpdateMessage", "uuid": ["x"], "updates": {"value": 1}})
    client.send({"type": "GuiUpdateMessage", "uuid": slider, "updates": [1, 2]})
    camera = {"type": "ViewerCameraMessage", "wxyz": [NAN] * 4, "position": [INF] * 3, "fov": NAN}
    client.send({**camera, "near": -1.0, "far": NAN, "image_height": -5, "image_width": 10**9,
                 "look_at": [NAN] * 3, "up_direction": [0.0, 0.0, 0.0]})  # fmt: skip


def markup_received(client: WireClient) -> list[str]:
    return [s for m in client.messages() for s in strings(m) if any(k in s for k in MARKERS)]


@pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")
def test_hostile_browsers_change_nothing_and_an_honest_one_still_drives(
    classroom: Playground,
) -> None:
    app = classroom
    honest, honest_id = connect(app)
    spectator, spec_id = connect(app)
    teacher, teacher_id = connect(app)
    # the honest browser takes the free seat; the hostile teacher unlocks with the passcode,
    # both through their own Control folders
    honest.gui(own(app, honest_id, "Request control")._impl.uuid, value=True)
    wait_for(lambda: app.access.driver == honest_id, "the honest browser to drive", 30)
    teacher.gui(own(app, teacher_id, "Teacher passcode")._impl.uuid, value=PASSCODE)
    teacher.gui(own(app, teacher_id, "Unlock teacher")._impl.uuid, value=True)
    wait_for(lambda: app.access.role(teacher_id) is Role.TEACHER, "the teacher unlock", 30)
    time.sleep(1.0)  # let the panels' first refreshes settle
    before = state(app)
    ticks, frames = app.sim.stats().ticks, honest.frames

    inputs = shared(app)
    # the spectator: everything, its own folder's inputs too, and a flood of every button
    attack_values(spectator, inputs, flood_clicks=True)
    own_inputs = dict(app.server.get_clients()[spec_id].gui._gui_input_handle_from_uuid)
    attack_values(spectator, own_inputs, flood_clicks=False)
    attack_messages(spectator, app, actions=True)
    # the teacher has every right: bad values only, and a flood of the expensive buttons (its
    # rate limits and their own checks refuse the rest: nothing to save, export or train on)
    attack_values(
        teacher, {k: h for k, h in inputs.items() if not isinstance(h, GuiButtonHandle)}, False
    )
    for text in ("Save episode", "Export HTML replay", "Quick evaluation", "Start finetune",
                  "Open-loop check", "Refresh list", "Refresh lists"):  # fmt: skip
        for _ in range(40):
            teacher.gui(by_label(app, text)._impl.uuid, value=True)
    attack_messages(teacher, app, actions=False)
    blocked_sync(app, spectator)
    blocked_sync(app, teacher)
    time.sleep(2.0)  # button callbacks run on viser's thread pool
    # the expensive buttons hit the teacher's per-browser limits, and it was told
    slow = {
        m["props"]["body"].split(" a minute")[0]
        for m in teacher.messages()
        if m.get("type") == "NotificationShowMessage" and m["props"]["title"] == "Slow down"
    }
    assert slow == {
        "At most 6 saves",
        "At most 3 exports",
        "At most 3 quick evaluations",
        "At most 2 finetune starts",
        "At most 3 open-loop checks",
        "At most 20 refreshes",
    }, slow
    assert teacher_id in app.gate.rates.tracked_clients()
    # what viser cannot decode ends the sender's own connection, nobody else's; what was
    # kept for a browser goes with it
    spectator.send({"type": "NoSuchMessage", "x": 1})
    teacher.send_raw(b"\x00garbage that is not msgpack\xff")
    for c, cid in ((spectator, spec_id), (teacher, teacher_id)):
        wait_for(c.closed.is_set, "the sender's connection to close", 10)
        wait_for(lambda cid=cid: cid not in app.server.get_clients(), "it to be gone", 10)
        wait_for(lambda cid=cid: cid not in app.gate.tracked_clients(), "its state freed", 10)
        assert cid not in app.inbound._conns and cid not in app.control._views
    assert not honest.closed.is_set()

    # the server is up and the sim still ticks and streams
    assert app.sim.is_alive() and app.sim.error is None
    wait_for(lambda: app.sim.stats().ticks > ticks + 30, "30 more control ticks", 30)
    wait_for(lambda: honest.frames > frames + 10, "the honest browser's stream", 30)
    assert app.sim.errors == 0
    # nothing shared changed: values, callbacks, liveness, seat, scene, runtime, data
    after = state(app)
    changed = {k: (before[k], v) for k, v in after.items() if before[k] != v}
    assert changed == {}, "\n".join(f"{k}: {a} -> {b}" for k, (a, b) in changed.items())
    # every kind of refusal was seen and counted
    kinds = app.inbound.rejections
    for kind in ("prop", "rights", "nonfinite", "range", "type", "markup", "length",
                 "control", "option", "blocked", "malformed"):  # fmt: skip
        assert kinds[kind] > 0, (kind, dict(kinds))
    # no browser was sent the markup, the honest one included
    assert markup_received(honest) == []
    assert markup_received(teacher) == []
    assert markup_received(spectator) == []
    # the hostile browsers were told why (as text, without the markup)
    notices = [m for m in teacher.messages() if m.get("type") == "NotificationShowMessage"]
    assert any("must be a finite number" in m["props"]["body"] for m in notices), notices[:5]

    # the honest driver still drives: a setting and an instruction
    g = app.panel.g_slider._impl.uuid
    honest.gui(g, value=0.5)
    wait_for(lambda: app.runtime.controller.config.threshold == 0.5, "the new threshold", 10)
    honest.gui(app.panel.text._impl.uuid, value="put the red cube in the bin")
    honest.gui(app.panel.run_button._impl.uuid, value=True)
    wait_for(lambda: app.runtime.status().state == "running", "the honest run", 30)
    assert app.runtime.status().instruction == "put the red cube in the bin"
    jaw = app.env.model.body("so100/Fixed_Jaw").id
    start = app.sim.latest().xpos[jaw].copy()
    wait_for(
        lambda: np.linalg.norm(app.sim.latest().xpos[jaw] - start) > 0.02, "the arm to move", 60
    )
    for c in (honest, spectator, teacher):
        c.close()


def test_a_drivers_markdown_is_escaped_in_every_browser(classroom: Playground) -> None:
    """Markup an honest driver types is shown as the same characters, not as markup."""
    app = classroom
    driver, driver_id = connect(app)
    watcher, _ = connect(app)
    driver.gui(own(app, driver_id, "Request control")._impl.uuid, value=True)
    wait_for(lambda: app.access.driver == driver_id, "the seat", 30)
    text = "put the red cube in the bin **now** [x](http://e.vil) `c`"
    driver.gui(app.panel.text._impl.uuid, value=text)
    driver.gui(app.panel.run_button._impl.uuid, value=True)
    line = wait_for(
        lambda: next(
            (s for m in watcher.messages() for s in strings(m) if "red cube" in s and "Run" in s),
            None,
        ),
        "the instruction's echo in the watcher",
        30,
    )
    assert r"\*\*now\*\*" in line and r"\[x\]" in line and "http:\\/\\/e.vil" in line, line
    assert "**now**" not in line and "`c`" not in line
