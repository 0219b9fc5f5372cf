"""Passcode back-off over viser's real protocol: a wrong passcode typed in a browser's Control
folder locks out its address, and reconnecting (a new browser id from the same address) does
not reset the wait; once it is over, the right passcode unlocks the teacher."""

from __future__ import annotations

import time
from pathlib import Path

from app.classroom.roles import Role
from app.ui.playground import Playground, ServeConfig
from tests.support.wire_client import WireClient, strings, wait_for

PASSCODE = "K7PMQ2XR9T"


def connect(app: Playground) -> tuple[WireClient, int]:
    before = set(app.server.get_clients())
    client = WireClient(app.port)
    (cid,) = wait_for(lambda: set(app.server.get_clients()) - before, "the browser", 60)
    wait_for(lambda: cid in app.control._views, "its Control folder", 30)
    return client, cid


def try_passcode(app: Playground, client: WireClient, cid: int, code: str) -> None:
    view = app.control._views[cid]
    client.gui(view.passcode._impl.uuid, value=code)
    client.gui(view.unlock._impl.uuid, value=True)


def told(client: WireClient, text: str) -> bool:
    return any(text in s for m in client.messages() for s in strings(m))


def test_backoff_survives_a_reconnect(tmp_path: Path) -> None:
    app = Playground(ServeConfig(port=0, data_dir=tmp_path / "data", teacher_passcode=PASSCODE))
    app.start()
    try:
        first, cid = connect(app)
        try_passcode(app, first, cid, "WRONGWRONG")
        wait_for(lambda: app.access.wrong_passcodes == 1, "the first refusal", 30)
        time.sleep(2.2)  # 2 s back-off, then a second wrong try: 4 s now
        try_passcode(app, first, cid, "WRONGAGAIN")
        wait_for(lambda: app.access.wrong_passcodes == 2, "the second refusal", 30)
        t_wrong = time.monotonic()
        assert told(first, "Wrong passcode")
        first.close()
        wait_for(lambda: cid not in app.server.get_clients(), "the first tab to go", 30)

        again, cid2 = connect(app)  # the same student, a new tab: a new browser id
        assert cid2 != cid
        try_passcode(app, again, cid2, PASSCODE)  # right, but within the 4 s back-off
        wait_for(lambda: told(again, "Too many wrong passcodes"), "the back-off to hold", 30)
        assert app.access.role(cid2) is Role.SPECTATOR
        time.sleep(max(0.0, 4.2 - (time.monotonic() - t_wrong)))
        try_passcode(app, again, cid2, PASSCODE)
        wait_for(lambda: app.access.role(cid2) is Role.TEACHER, "the unlock after the wait", 30)
        again.close()
    finally:
        app.stop()
