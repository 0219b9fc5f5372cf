"""`InboundFilter` over viser's real websocket protocol: a hostile client that speaks the wire
format directly changes nothing, an honest one still works, and the pin fails loudly."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import viser

from app.classroom.checks import Refusal, Refused, check_pose, check_value
from app.classroom.inbound import InboundFilter
from tests.support.wire_client import WireClient, wait_for

NAN, INF = float("nan"), float("inf")


@dataclass
class Rig:
    """A real server with one input of each kind the app uses, each logging its callbacks."""

    server: viser.ViserServer
    h: dict[str, Any]
    events: dict[str, list[tuple[int | None, Any]]] = field(default_factory=dict)
    clients: list[WireClient] = field(default_factory=list)

    def connect(self) -> tuple[WireClient, int]:
        before = set(self.server.get_clients())
        client = WireClient(self.server.get_port())
        self.clients.append(client)
        wait_for(lambda: set(self.server.get_clients()) - before, "the client to register")
        (cid,) = set(self.server.get_clients()) - before
        return client, cid

    def sync(self, client: WireClient, cid: int) -> None:
        """Wait until everything `client` sent so far was filtered: viser dispatches one
        connection's messages in order, so its click on the sentinel comes last."""
        n = len(self.events["sentinel"])
        client.gui(self.h["sentinel"]._impl.uuid, value=True)
        wait_for(lambda: len(self.events["sentinel"]) > n, "the sentinel click")

    def log(self, name: str) -> Callable[[Any], None]:
        self.events[name] = []

        def cb(event: Any) -> None:
            target = event.target
            value = target.value if hasattr(target, "value") else (event.phase, target.position)
            self.events[name].append((event.client_id, value))

        return cb


@pytest.fixture
def rig() -> Iterator[Rig]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    gui = server.gui
    h = {
        "slider": gui.add_slider("g", min=0.0, max=10.0, step=0.5, initial_value=5.0),
        "number": gui.add_number("steps", 8, min=1, max=100, step=1),
        "text": gui.add_text("instruction", "hello"),
        "dropdown": gui.add_dropdown("agg", ("a", "b", "c"), initial_value="a"),
        "checkbox": gui.add_checkbox("show", False),
        "button": gui.add_button("Run"),
        "cancel": gui.add_button("Cancel", disabled=True),
        "sentinel": gui.add_button("sentinel"),
        "gizmo": server.scene.add_transform_controls("/gizmo", position=(0.1, 0.2, 0.3)),
    }
    r = Rig(server, h)
    for name, handle in h.items():
        (handle.on_click if hasattr(handle, "on_click") else handle.on_update)(r.log(name))
    try:
        yield r
    finally:
        for c in r.clients:
            c.close()
        server.stop()


def _state(h: dict[str, Any]) -> dict[str, Any]:
    """What everyone sees: values, attached callbacks, liveness."""
    out: dict[str, Any] = {}
    for name, handle in h.items():
        if name == "sentinel":  # clicked on purpose by `Rig.sync`
            continue
        if name == "gizmo":
            out[name] = (
                tuple(handle.position),
                tuple(handle.wxyz),
                len(handle._impl_aux.update_cb),
            )
        else:
            impl = handle._impl
            cbs, sync = len(impl.update_cb), impl.sync_cb is not None
            out[name] = (impl.value, cbs, sync, impl.removed, impl.is_button, impl.uuid, impl.props)
    return out


@pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")
def test_hostile_client_changes_nothing_and_honest_client_still_works(rig: Rig) -> None:
    h, server = rig.h, rig.server
    # a per-browser input, as the Control folder builds one for each client
    own: dict[int, Any] = {}
    server.on_client_connect(lambda c: own.__setitem__(c.client_id, c.gui.add_text("code", "")))
    f = InboundFilter.install(server)
    bad, bad_id = rig.connect()
    good, good_id = rig.connect()
    wait_for(lambda: bad_id in own and good_id in own, "the per-client inputs")
    before = _state(h)
    own_before = own[bad_id].value

    u = {name: handle._impl.uuid for name, handle in h.items() if name != "gizmo"}
    R = Refusal
    cases: list[tuple[str, dict[str, Any], Counter[str]]] = [
        # properties a stock client never sends: dropped (the whole message when no value)
        ("slider", {"update_cb": []}, Counter({R.PROP: 1})),
        ("slider", {"removed": True}, Counter({R.PROP: 1})),
        ("slider", {"_impl": None, "min": -1e9, "zzz": 1}, Counter({R.PROP: 1})),
        ("button", {"removed": True}, Counter({R.PROP: 1})),  # would also fire on_click
        ("button", {"update_cb": []}, Counter({R.PROP: 1})),
        ("cancel", {"disabled": False}, Counter({R.PROP: 1})),
        ("text", {"visible": False}, Counter({R.PROP: 1})),
        ("dropdown", {"options": ["evil"]}, Counter({R.PROP: 1})),
        ("dropdown", {"sync_cb": None}, Counter({R.PROP: 1})),
        ("number", {"props": {}}, Counter({R.PROP: 1})),  # would drop its min/max
        ("checkbox", {"is_button": True, "uuid": "x"}, Counter({R.PROP: 1})),
        # numbers
        ("slider", {"value": NAN}, Counter({R.NONFINITE: 1})),
        ("slider", {"value": INF}, Counter({R.NONFINITE: 1})),
        ("slider", {"value": -INF}, Counter({R.NONFINITE: 1})),
        ("slider", {"value": 1e308}, Counter({R.RANGE: 1})),
        ("slider", {"value": -1e308}, Counter({R.RANGE: 1})),
        ("slider", {"value": 10.5}, Counter({R.RANGE: 1})),
        ("slider", {"value": 2**64 - 1}, Counter({R.RANGE: 1})),
        ("slider", {"value": "7"}, Counter({R.TYPE: 1})),
        ("slider", {"value": True}, Counter({R.TYPE: 1})),
        ("slider", {"value": None}, Counter({R.TYPE: 1})),
        ("slider", {"value": [1, 2]}, Counter({R.TYPE: 1})),
        ("slider", {"value": NAN, "update_cb": []}, Counter({R.PROP: 1, R.NONFINITE: 1})),
        ("number", {"value": 0}, Counter({R.RANGE: 1})),
        ("number", {"value": 101}, Counter({R.RANGE: 1})),
        ("number", {"value": 8.5}, Counter({R.TYPE: 1})),
        ("number", {"value": NAN}, Counter({R.NONFINITE: 1})),
        # text
        ("text", {"value": "x" * 201}, Counter({R.LENGTH: 1})),
        ("text", {"value": "<img src=x onerror=alert(1)>"}, Counter({R.MARKUP: 1})),
        ("text", {"value": "a\x00b"}, Counter({R.CONTROL: 1})),
        ("text", {"value": "a\nb"}, Counter({R.CONTROL: 1})),
        ("text", {"value": "\u202eevil"}, Counter({R.CONTROL: 1})),
        ("text", {"value": 123}, Counter({R.TYPE: 1})),
        # choices and booleans
        ("dropdown", {"value": "d"}, Counter({R.OPTION: 1})),
        ("dropdown", {"value": 1}, Counter({R.OPTION: 1})),
        ("checkbox", {"value": 1}, Counter({R.TYPE: 1})),
        ("checkbox", {"value": "true"}, Counter({R.TYPE: 1})),
        ("button", {"value": False}, Counter({R.TYPE: 1})),
        ("cancel", {"value": True}, Counter({R.DISABLED: 1})),  # a disabled button clicked
    ]
    expected: Counter[str] = Counter()
    for name, updates, kinds in cases:
        bad.gui(u[name], **updates)
        expected.update({k.value: n for k, n in kinds.items()})
    bad.send({"type": "GuiUpdateMessage", "uuid": ["x"], "updates": {"value": 1}})
    bad.send({"type": "GuiUpdateMessage", "uuid": u["slider"], "updates": [1]})
    expected[R.MALFORMED] += 2
    bad.gui("no-such-uuid", value=1.0, update_cb=[])  # nobody's input: ignored, as viser does
    # its own per-client input
    bad.gui(own[bad_id]._impl.uuid, update_cb=[], value="<script>")
    expected.update({R.PROP: 1, R.MARKUP: 1})
    # the gizmo: a drag with poses viser would store unchecked
    bad.gizmo("DragStart", "/gizmo")
    for pos, wxyz, kind in [
        ((NAN, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), R.NONFINITE),
        ((1e308, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), R.RANGE),
        ((200.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), R.RANGE),  # > DEFAULT_POSE_ABS_MAX [m]
        ((0.0, 0.0), (1.0, 0.0, 0.0, 0.0), R.TYPE),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), R.RANGE),  # not a unit quaternion
        ((0.0, 0.0, 0.0), (INF, 0.0, 0.0, 0.0), R.NONFINITE),
    ]:
        bad.gizmo("Update", "/gizmo", position=list(pos), wxyz=list(wxyz))
        expected[kind] += 1
    bad.gizmo("DragEnd", "/gizmo")
    bad.gizmo("DragEnd", "/gizmo")  # a second end without a start
    expected[R.SEQUENCE] += 1
    rig.sync(bad, bad_id)

    assert f.rejections == expected
    assert _state(h) == before  # values, callbacks, liveness: unchanged for everyone
    assert own[bad_id].value == own_before and len(own[bad_id]._impl.update_cb) == 0
    wait_for(lambda: len(rig.events["gizmo"]) == 2, "the drag start and end callbacks")
    assert [phase for _, (phase, _) in rig.events["gizmo"]] == ["start", "end"]
    assert rig.events["button"] == [] and rig.events["slider"] == []
    # the hostile client's own display was put back to the server's value
    wait_for(lambda: 5.0 in bad.values_for(u["slider"]), "the slider restore")
    assert set(bad.values_for(u["slider"])) == {5.0}

    # positive control: an honest client's legitimate values apply, fire the callbacks and
    # reach the other client
    good.gui(u["slider"], value=7.5)
    good.gui(u["number"], value=42)
    good.gui(u["text"], value="put the red cube in the bin")
    good.gui(u["dropdown"], value="b")
    good.gui(u["checkbox"], value=True)
    good.gui(u["button"], value=True)
    good.gui(own[good_id]._impl.uuid, value="123456")
    good.gizmo("DragStart", "/gizmo")
    good.gizmo("Update", "/gizmo", position=[0.2, 0.1, 0.25], wxyz=[0.0, 1.0, 0.0, 0.0])
    good.gizmo("DragEnd", "/gizmo")
    rig.sync(good, good_id)
    wait_for(lambda: len(rig.events["gizmo"]) == 5, "the honest drag callbacks")
    wait_for(lambda: all(rig.events[n] for n in ("slider", "number", "dropdown", "button")), "cbs")
    assert h["slider"].value == 7.5 and h["number"].value == 42
    assert h["text"].value == "put the red cube in the bin"
    assert h["dropdown"].value == "b" and h["checkbox"].value is True
    assert own[good_id].value == "123456" and own[bad_id].value == own_before
    assert tuple(h["gizmo"].position) == (0.2, 0.1, 0.25)
    for name, value in [("slider", 7.5), ("number", 42), ("dropdown", "b"), ("button", True)]:
        assert rig.events[name] == [(good_id, value)], name
    assert [ph for _, (ph, _) in rig.events["gizmo"][2:]] == ["start", "update", "end"]
    wait_for(lambda: 7.5 in bad.values_for(u["slider"]), "the broadcast to the other client")
    assert "b" in bad.values_for(u["dropdown"])
    assert f.rejections == expected  # nothing honest was refused
    assert f.last_accepted(h["slider"]).value == 7.5  # type: ignore[union-attr]
    assert f.last_accepted(h["slider"]).client_id == good_id  # type: ignore[union-attr]


def test_rights_are_checked_before_viser_changes_state(rig: Rig) -> None:
    h, server = rig.h, rig.server
    allowed: set[int] = set()
    told: list[tuple[int, str, str]] = []

    def allow(cid: int, handle: Any) -> bool | str:
        return cid in allowed or "spectators watch only"

    def broken(cid: int, handle: Any) -> bool:
        raise RuntimeError("boom")

    f = InboundFilter.install(
        server,
        allow=allow,
        on_reject=lambda c, hd, why, kind: told.append(
            (c, getattr(hd, "label", None) or hd.name, why)
        ),
    )
    f.register(h["checkbox"], allow=lambda cid, handle: True)  # anyone may tick this one
    f.register(h["number"], allow=broken)  # a failing check refuses
    f.register(h["sentinel"], allow=lambda cid, handle: True)
    spectator, spec_id = rig.connect()
    driver, driver_id = rig.connect()
    allowed.add(driver_id)

    spectator.gui(h["slider"]._impl.uuid, value=7.0)
    spectator.gui(h["button"]._impl.uuid, value=True)
    spectator.gui(h["checkbox"]._impl.uuid, value=True)
    spectator.gui(h["number"]._impl.uuid, value=9)
    spectator.gizmo("DragStart", "/gizmo")
    spectator.gizmo("Update", "/gizmo", position=[0.0, 0.0, 0.0], wxyz=[1.0, 0.0, 0.0, 0.0])
    spectator.gizmo("DragEnd", "/gizmo")
    rig.sync(spectator, spec_id)
    assert h["slider"].value == 5.0 and h["number"].value == 8
    assert tuple(h["gizmo"].position) == (0.1, 0.2, 0.3)
    assert rig.events["slider"] == rig.events["button"] == rig.events["gizmo"] == []
    wait_for(lambda: rig.events["checkbox"] == [(spec_id, True)], "the permitted tick")
    assert h["checkbox"].value is True
    assert f.rejections == Counter({Refusal.RIGHTS: 5, Refusal.SEQUENCE: 1})
    assert (spec_id, "g", "spectators watch only") in told
    assert (spec_id, "steps", "internal error while checking rights") in told

    driver.gui(h["slider"]._impl.uuid, value=7.0)
    driver.gui(h["button"]._impl.uuid, value=True)
    rig.sync(driver, driver_id)
    wait_for(lambda: rig.events["slider"] and rig.events["button"], "the driver's callbacks")
    assert h["slider"].value == 7.0
    assert rig.events["slider"] == [(driver_id, 7.0)]
    assert rig.events["button"] == [(driver_id, True)]


def test_values_checked_per_input_kind(rig: Rig) -> None:
    gui = rig.server.gui
    vec = gui.add_vector3("target", (0.0, 0.0, 0.0), min=(-1.0, -1.0, 0.0), max=(1.0, 1.0, 1.0))
    rgb = gui.add_rgb("colour", (10, 20, 30))
    multi = gui.add_multi_slider("range", min=0, max=10, step=1, initial_value=(2, 8))
    group = gui.add_button_group("mode", ("sim", "real"))
    free = gui.add_number("free", 1.0)
    assert check_value(vec, [0.5, -0.5, 0.5]) == (0.5, -0.5, 0.5)
    assert check_value(rgb, [255, 0, 7]) == (255, 0, 7)
    assert check_value(multi, [3, 4]) == (3, 4)
    assert check_value(group, "real") == "real"
    assert check_value(free, 1e6) == 1e6
    for handle, value, kind in [
        (vec, [0.0, 0.0, -0.1], Refusal.RANGE),  # z min is 0
        (vec, [0.0, NAN, 0.0], Refusal.NONFINITE),
        (vec, [0.0, 0.0], Refusal.TYPE),
        (rgb, [256, 0, 0], Refusal.RANGE),
        (rgb, [0.5, 0, 0], Refusal.TYPE),
        (multi, [8, 2], Refusal.RANGE),  # thumbs out of order
        (multi, [2, 11], Refusal.RANGE),
        (group, "fake", Refusal.OPTION),
        (free, 1e308, Refusal.RANGE),  # no min/max: capped at DEFAULT_ABS_MAX
    ]:
        with pytest.raises(Refused) as e:
            check_value(handle, value)
        assert e.value.kind is kind, (handle.label, value)
    f = InboundFilter.install(rig.server)
    f.register(rig.h["text"], max_len=5, allow_markup=True)
    f.register(rig.h["slider"], bounds=((0.0, 2.0),))
    f.register(rig.h["gizmo"], bounds=((-0.5, 0.5), (-0.5, 0.5), (0.0, 0.6)))
    client, cid = rig.connect()
    client.gui(rig.h["text"]._impl.uuid, value="<b>")  # markup allowed, within 5
    client.gui(rig.h["text"]._impl.uuid, value="<b>xyz")  # 6 > 5
    client.gui(rig.h["slider"]._impl.uuid, value=3.0)  # within min/max, outside the bounds
    client.gizmo("DragStart", "/gizmo")
    client.gizmo("Update", "/gizmo", position=[0.0, 0.0, -0.1], wxyz=[1.0, 0.0, 0.0, 0.0])
    client.gizmo("DragEnd", "/gizmo")
    rig.sync(client, cid)
    assert rig.h["text"].value == "<b>" and rig.h["slider"].value == 5.0
    assert tuple(rig.h["gizmo"].position) == (0.1, 0.2, 0.3)
    assert f.rejections == Counter({Refusal.LENGTH: 1, Refusal.RANGE: 2})


def test_pose_small_drift_is_normalised_large_refused() -> None:
    _, q = check_pose([0.0, 0.0, 0.0], [0.0, 0.0, 1.004, 0.0])
    assert q == (0.0, 0.0, 1.0, 0.0)
    assert math.isclose(math.hypot(*check_pose([0, 0, 0], [0.7, 0.7, 0.1, 0.1])[1]), 1.0)
    with pytest.raises(Refused):
        check_pose([0.0, 0.0, 0.0], [1.5, 0.0, 0.0, 0.0])
