"""The per-browser "Control" folder: who you are, who drives now, Request / Release / Hand over,
and the teacher's passcode unlock, Take control and End turn.

Each browser gets its own folder (`client.gui`), rebuilt on every connect; its inputs may be used
by that browser whatever its role (the passcode box is capped at `PASSCODE_MAX_CHARS`). A
disconnect releases that browser's seat and frees everything kept for it (`Gate.forget`; the
teleop panel drops a drag that browser was holding). A thread
refreshes every folder's status line at `rate_hz`, which is also when an idle driver's seat is
seen to expire. With open access (loopback, no passcode) no folder is built: the single local
user has every right and sees no prompt.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import viser

from app.classroom.gate import EVERYONE, Gate
from app.classroom.roles import NotAllowed, Role
from app.limits import PASSCODE_MAX_CHARS
from app.ui.refresh import RefreshLoop

log = logging.getLogger(__name__)


@dataclass
class _View:
    """The widgets of one browser's folder."""

    status: viser.GuiMarkdownHandle
    request: viser.GuiButtonHandle
    release: viser.GuiButtonHandle
    hand_to: viser.GuiDropdownHandle
    hand_over: viser.GuiButtonHandle
    passcode: viser.GuiTextHandle
    unlock: viser.GuiButtonHandle
    end_turn: viser.GuiButtonHandle
    shown: str = ""


def browser_label(client_id: int) -> str:
    return f"browser {client_id}"


class ControlPanel:
    """Builds and refreshes one "Control" folder per connected browser; see the module doc."""

    def __init__(
        self,
        server: viser.ViserServer,
        gate: Gate,
        order: float | None = None,
        rate_hz: float = 2.0,
        address_of: Callable[[int], str | None] = lambda client_id: None,
    ) -> None:
        """`order` places the folder among the shared GUI elements; `address_of(client_id)` is
        a browser's remote address (what wrong passcodes are counted against)."""
        self.server, self.gate, self.access = server, gate, gate.access
        self._order = order
        self._address_of = address_of
        self._views: dict[int, _View] = {}
        self._lock = threading.Lock()
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self._loop = RefreshLoop("control-panel", rate_hz, self.refresh)

    # ---- connect / disconnect -------------------------------------------------------------------
    def _connect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        self.access.connect(cid, self._address_of(cid))
        if self.access.open_access:
            return
        gui, gate = client.gui, self.gate
        with gui.add_folder("Control", order=self._order):
            status = gui.add_markdown("")
            request = gui.add_button("Request control", color="green")
            release = gui.add_button("Release control")
            hand_to = gate.value(
                gui.add_dropdown("Hand over to", ("(nobody else here)",)), EVERYONE
            )
            hand_over = gui.add_button("Hand over")
            passcode = gate.value(
                gui.add_text("Teacher passcode", "", hint="given when the server started"),
                EVERYONE,
                max_len=PASSCODE_MAX_CHARS,
            )
            unlock = gui.add_button("Unlock teacher")
            end_turn = gui.add_button("End driver's turn", color="red", visible=False)
        gate.button(request, EVERYONE, lambda _: self._request(cid))
        gate.button(release, EVERYONE, lambda _: self._release(cid))
        gate.button(hand_over, EVERYONE, lambda _: self._hand_over(cid))
        gate.button(unlock, EVERYONE, lambda _: self._unlock(cid))
        gate.button(end_turn, EVERYONE, lambda _: self._end_turn(cid))
        view = _View(status, request, release, hand_to, hand_over, passcode, unlock, end_turn)
        with self._lock:
            self._views[cid] = view
        self.refresh()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        self.gate.forget(cid)
        with self._lock:
            self._views.pop(cid, None)
        self.refresh()

    # ---- actions ------------------------------------------------------------------------------
    def _request(self, cid: int) -> None:
        if self.access.request_control(cid):
            self.gate.tell(cid, "You are driving now.", title="Control")
        else:
            driver = self.access.driver
            who = browser_label(driver) if driver is not None else "someone"
            self.gate.tell(cid, f"{who} is driving; ask them to hand over.", title="Control")
        self.refresh()

    def _release(self, cid: int) -> None:
        self.access.release(cid)
        self.refresh()

    def _hand_over(self, cid: int) -> None:
        with self._lock:
            view = self._views.get(cid)
        if view is None:
            return
        try:
            to = int(str(self.gate.read(view.hand_to)).removeprefix("browser "))
            self.access.hand_over(cid, to)
            self.gate.tell(to, f"{browser_label(cid)} handed control to you.", title="Control")
        except ValueError:
            self.gate.tell(cid, "Pick a connected browser to hand over to.")
        except NotAllowed as e:
            self.gate.tell(cid, str(e))
        self.refresh()

    def _unlock(self, cid: int) -> None:
        with self._lock:
            view = self._views.get(cid)
        if view is None:
            return
        code = self.gate.read(view.passcode)
        view.passcode.value = ""
        try:
            ok = self.access.unlock_teacher(cid, code)
        except NotAllowed as e:
            self.gate.tell(cid, str(e))
            return
        if ok:
            self.gate.tell(cid, "Teacher mode: you may do everything.", title="Control")
        else:
            self.gate.tell(cid, "Wrong passcode.")
        self.refresh()

    def _end_turn(self, cid: int) -> None:
        try:
            self.access.end_turn(cid)
        except NotAllowed as e:
            self.gate.tell(cid, str(e))
        self.refresh()

    # ---- refresh ------------------------------------------------------------------------------
    def start(self) -> None:
        self._loop.start()

    def stop(self) -> None:
        self._loop.stop()

    def driving_now(self) -> str:
        """'browser N' or 'nobody' (for every browser's status line)."""
        driver = self.access.driver
        return "nobody" if driver is None else browser_label(driver)

    def refresh(self) -> None:
        """Bring every browser's folder up to date (roles, who drives, hand-over choices)."""
        driver = self.access.driver  # also expires an idle seat
        with self._lock:
            views = dict(self._views)
        others_all = [browser_label(c) for c in sorted(views)]
        connected = self.server.get_clients()
        for cid, view in views.items():
            if cid not in connected:
                continue  # leaving: its disconnect callback drops the view
            role = self.access.role(cid)
            you = browser_label(cid)
            drives = "nobody" if driver is None else browser_label(driver)
            if driver == cid:
                drives = "**you**"
            text = f"**You:** {you}, {role.value} · **driving now:** {drives}"
            if text != view.shown:
                view.status.content = text
                view.shown = text
            teacher = role is Role.TEACHER
            others = tuple(o for o in others_all if o != you) or ("(nobody else here)",)
            if tuple(view.hand_to.options) != others:
                view.hand_to.options = others
            label = "Take control" if teacher else "Request control"
            if view.request.label != label:
                view.request.label = label
            self._show(view.request, driver != cid)
            self._show(view.release, driver == cid)
            self._show(view.hand_over, driver == cid or teacher)
            self._show(view.hand_to, driver == cid or teacher)
            self._show(view.passcode, not teacher)
            self._show(view.unlock, not teacher)
            self._show(view.end_turn, teacher and driver is not None and driver != cid)

    @staticmethod
    def _show(handle: viser.GuiInputHandle, visible: bool) -> None:
        if handle.visible != visible:
            handle.visible = visible
