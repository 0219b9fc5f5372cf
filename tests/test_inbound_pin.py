"""The inbound filter's pin on viser's internals fails loudly and closed, and stock viser
without it applies anything (the attacks the filter stops are real); split from
test_inbound.py, whose rig it uses."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import pytest
import viser
from viser import _messages as vm
from viser._gui_api import GuiApi

import tests.test_inbound as base
from app.classroom.checks import Refusal
from app.classroom.inbound import InboundFilter
from app.classroom.viser_pin import InboundPinError
from tests.support.wire_client import wait_for
from tests.test_inbound import Rig

NAN, INF = float("nan"), float("inf")

rig = base.rig  # the fixture: a server with one input of each kind and the filter


@pytest.mark.parametrize("break_it", ["version", "handler", "fingerprint", "attribute", "twice"])
def test_pin_fails_loudly(rig: Rig, monkeypatch: pytest.MonkeyPatch, break_it: str) -> None:
    server = rig.server
    ws = server._websock_server
    expect = {
        "version": "viser.__version__ is '9.9.9'",
        "handler": "GuiUpdateMessage handlers on WebsockServer are []",
        "fingerprint": "GuiApi._handle_gui_updates changed",
        "attribute": "GuiApi has no _gui_input_handle_from_uuid",
        "twice": "already installed",
    }[break_it]
    if break_it == "version":
        monkeypatch.setattr(viser, "__version__", "9.9.9")
    elif break_it == "handler":
        monkeypatch.setitem(ws._incoming_handlers, vm.GuiUpdateMessage, [])
    elif break_it == "fingerprint":

        async def _handle_gui_updates(self: Any, client_id: int, message: Any) -> None:
            pass

        monkeypatch.setattr(GuiApi, "_handle_gui_updates", _handle_gui_updates)
    elif break_it == "attribute":
        monkeypatch.delattr(server.gui, "_gui_input_handle_from_uuid")
    else:
        InboundFilter.install(server)
    handlers = {cls: list(cbs) for cls, cbs in ws._incoming_handlers.items()}
    with pytest.raises(InboundPinError, match=expect.replace("[", r"\[").replace("]", r"\]")):
        InboundFilter.install(server)
    assert {cls: list(cbs) for cls, cbs in ws._incoming_handlers.items()} == handlers


def test_without_the_filter_viser_applies_anything(rig: Rig) -> None:
    """The control for the tests above: the same wire messages do reach viser's state."""
    h = rig.h
    client, cid = rig.connect()
    client.gui(h["slider"]._impl.uuid, value=NAN)
    client.gui(h["checkbox"]._impl.uuid, update_cb=[])
    client.gui(h["dropdown"]._impl.uuid, sync_cb=None)  # no more sync to other browsers
    client.gui(h["button"]._impl.uuid, removed=True)
    rig.sync(client, cid)
    assert math.isnan(h["slider"].value)
    assert h["checkbox"]._impl.update_cb == []
    assert h["dropdown"]._impl.sync_cb is None
    assert h["button"]._impl.removed is True


def test_a_connection_that_fails_the_pin_fails_closed(
    rig: Rig, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import app.classroom.inbound as inbound

    own: dict[int, Any] = {}
    rig.server.on_client_connect(
        lambda c: own.__setitem__(c.client_id, c.gui.add_text("code", "old"))
    )
    InboundFilter.install(rig.server)

    def changed(iface: Any, *args: Any) -> Any:
        raise InboundPinError("the connection's table differs")

    monkeypatch.setattr(inbound, "_entries", changed)
    client, cid = rig.connect()
    wait_for(lambda: cid in own, "the per-client input")
    client.gui(own[cid]._impl.uuid, value="new")  # its own input: no handler left
    client.gui(rig.h["slider"]._impl.uuid, value=6.0)  # shared: still filtered and applied
    rig.sync(client, cid)
    assert own[cid].value == "old" and rig.h["slider"].value == 6.0
    assert "fails closed" in caplog.text


def test_share_tunnel_and_uploads_are_never_started(rig: Rig) -> None:
    """viser would open its share tunnel (publishing the server on the internet) for any
    browser's ShareUrlRequest, and buffer an upload for the uuid of any input: both dropped."""
    server = rig.server
    asked: list[str] = []
    server.request_share_url = lambda *a, **k: asked.append("share")  # type: ignore[method-assign]
    f = InboundFilter.install(server)
    client, cid = rig.connect()
    slider = rig.h["slider"]._impl.uuid
    client.send({"type": "ShareUrlRequest"})
    client.send({"type": "ShareUrlDisconnect"})
    client.send(
        {
            "type": "FileTransferStartUpload",
            "source_component_uuid": slider,
            "transfer_uuid": "t1",
            "filename": "x.bin",
            "mime_type": "application/octet-stream",
            "part_count": 2,
            "size_bytes": 10**9,
        }
    )
    client.send(
        {
            "type": "FileTransferPart",
            "source_component_uuid": slider,
            "transfer_uuid": "t1",
            "part_index": 0,
            "content": b"x" * 1000,
        }
    )
    rig.sync(client, cid)
    assert f.rejections == Counter({Refusal.BLOCKED: 4})
    assert asked == [] and server.gui._current_file_upload_states == {}
