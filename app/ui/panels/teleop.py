"""The teleop panel: a transform gizmo at the gripper, gripper buttons and slider, keyboard jog
(viser commands with hotkeys), and Take over / Hand back between a person and the policy.

The gizmo sits at the tool centre point whenever nobody drags it (refreshed at `rate_hz` from
the sim's latest snapshot through forward kinematics on this panel's own `MjData`). Gizmo
callbacks are `async` so their start/update/end phases arrive in order; they only record the
newest request in the `TeleopDriver` (no blocking work on viser's event loop). The inbound
filter checks the drive right and the pose (finite, unit quaternion, within `GIZMO_BOUNDS_M`)
of every drag update before viser stores it; a drag whose browser loses the seat (handed over,
ended, expired, gone) is dropped at once and the arm holds.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import mujoco
import numpy as np
import viser

from app.classroom.checks import Refused, finite_in
from app.classroom.gate import Gate
from app.classroom.roles import Right
from app.limits import GIZMO_BOUNDS_M, JOG_STEP_MM
from app.runtime.policy_runtime import InstructionRefused, PolicyRuntime
from app.runtime.sim_thread import SimThread
from app.runtime.teleop import TeleopDriver
from app.ui.refresh import RefreshLoop
from app.ui.text import md_escape
from scenes.tabletop import TCP_SITE

log = logging.getLogger(__name__)

GIZMO = "/teleop/target"
#: (label, hotkey, unit direction) of the keyboard jog commands, world frame.
#: (label, hotkey, unit direction) of the keyboard jog commands, world frame. Not W/A/S/D/Q/E
#: or the arrows: viser's client flies its camera with those (CameraControls.tsx).
JOG_KEYS = (
    ("Jog +x (forward)", "I", (1.0, 0.0, 0.0)),
    ("Jog -x (back)", "K", (-1.0, 0.0, 0.0)),
    ("Jog +y (left)", "J", (0.0, 1.0, 0.0)),
    ("Jog -y (right)", "L", (0.0, -1.0, 0.0)),
    ("Jog +z (up)", "R", (0.0, 0.0, 1.0)),
    ("Jog -z (down)", "F", (0.0, 0.0, -1.0)),
)
#: The keys viser's client moves its camera with (`event.code`s): jog keys must avoid them.
VISER_CAMERA_KEYS = frozenset("WASDQE") | {"ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"}


class TcpFK:
    """TCP pose from a full `qpos` (own `MjData`; use on one thread)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model, self.data = model, mujoco.MjData(model)
        self._site = model.site(TCP_SITE).id

    def pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3,) [m] position and (4,) wxyz of the TCP at `qpos` (nq,)."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, self.data.site_xmat[self._site])
        return self.data.site_xpos[self._site].copy(), wxyz


class TeleopPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        sim: SimThread,
        runtime: PolicyRuntime,
        driver: TeleopDriver,
        last_instruction: Callable[[], str],
        notify: Callable[[str, str], None],
        rate_hz: float = 10.0,
        gate: Gate | None = None,
    ) -> None:
        """`gate` decides which browsers may drive (default: everyone)."""
        self.server, self.sim, self.runtime, self.driver = server, sim, runtime, driver
        self.gate = gate or Gate.open(server)
        self._last_instruction, self._notify = last_instruction, notify
        self.fk = TcpFK(sim.env.model)
        self.dragging = False
        self.drags = 0  # drags started (for tests and the status line)
        self.drops = 0  # drags dropped before their end (seat lost, browser gone)
        self._drag_client: int | None = None
        self._drag_lock = threading.Lock()  # the drag state: viser's loop, seat changes
        self._resume = ""  # the instruction that was running when a person took over
        self._build()
        self._loop = RefreshLoop("teleop-panel", rate_hz, self.refresh)

    # ---- GUI -------------------------------------------------------------------------------------
    def _build(self) -> None:
        scene, gui = self.server.scene, self.server.gui
        pos, wxyz = self.fk.pose(self.sim.latest().qpos)
        self.gizmo = scene.add_transform_controls(
            GIZMO, scale=0.12, line_width=4.0, depth_test=False, position=pos, wxyz=wxyz
        )
        gate = self.gate
        if gate.inbound is not None:
            gate.inbound.register(
                self.gizmo, allow=gate.allow_for(Right.DRIVE), bounds=GIZMO_BOUNDS_M
            )
        self.gizmo.on_update(self._on_gizmo)
        self.server.on_client_disconnect(self._on_disconnect)
        gate.access.on_seat_change(self._on_seat_change)
        with gui.add_folder("Teleop"):
            self.take_button = gui.add_button("Take over", hint="Stop the policy; drive by hand")
            self.back_button = gui.add_button("Hand back", hint="Resume the last instruction")
            self.open_button = gui.add_button("Open gripper")
            self.close_button = gui.add_button("Close gripper")
            self.gripper = gui.add_slider("gripper [0..100]", 0.0, 100.0, 1.0, 50.0)
            self.jog_step = gui.add_slider("jog step [mm]", 1.0, 50.0, 1.0, 10.0)
            self.message = gui.add_markdown("Drag the gizmo at the gripper, or jog: W/S A/D E/Q")
        D = Right.DRIVE
        gate.button(self.take_button, D, lambda _: self.take_over())
        gate.button(self.back_button, D, lambda e: self.hand_back())
        gate.button(self.open_button, D, lambda e: self._grip(100.0, e.client))
        gate.button(self.close_button, D, lambda e: self._grip(0.0, e.client))
        gate.value(self.gripper, D, self._gripper_moved)
        gate.value(self.jog_step, D)
        for label, key, direction in JOG_KEYS:
            cmd = gui.add_command(label, hotkey=key, description="Teleop: move the gripper")
            cmd.on_trigger(gate.on(D, self._jog_cb(np.array(direction))))
        for label, key, value in (("Open gripper", "O", 100.0), ("Close gripper", "C", 0.0)):
            cmd = gui.add_command(label, hotkey=key, description="Teleop gripper")
            cmd.on_trigger(gate.on(D, lambda e, v=value: self._grip(v, e.client)))

    # ---- actions ---------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.sim.driver is self.driver

    def take_over(self) -> None:
        """A person drives from now: the policy run stops, the arm holds where it is."""
        if not self.active:
            if self.sim.driver is self.runtime.driver:  # remember what to hand back to
                self._resume = self.runtime.status().instruction or self._resume
            self.runtime.stop()
            self.driver.hold()
            self.sim.set_driver(self.driver)
            self.message.content = "**Teleop:** you have control"

    def hand_back(self) -> None:
        """Resume instruction following with the last instruction."""
        text = self._resume or self._last_instruction()
        try:
            text = self.runtime.run(text)
        except (InstructionRefused, ValueError) as e:
            self.message.content = f"**Not handed back:** {md_escape(e)}"
            self._notify("warning", f"hand back refused: {e}")
            return
        self.driver.release()
        self.sim.set_driver(self.runtime.driver)
        self.message.content = f"**Policy has control:** {md_escape(text)}"

    def _grip(self, value: float, client: viser.ClientHandle | None) -> None:
        if client is None:  # set from Python, not by a person
            return
        self.take_over()
        self.driver.set_gripper(finite_in(value, 0.0, 100.0))

    def _gripper_moved(self, event: viser.GuiEvent) -> None:
        try:
            value = finite_in(self.gate.read(self.gripper), 0.0, 100.0)
        except Refused as e:
            self.gate.tell(event.client_id, f"{self.gripper.label}: {e.reason}")
            return
        self._grip(value, event.client)

    def _jog_cb(self, direction: np.ndarray) -> Callable[[viser.CommandEvent], None]:
        def cb(event: viser.CommandEvent) -> None:
            step_mm = finite_in(self.gate.read(self.jog_step), *JOG_STEP_MM)
            self.take_over()
            self.driver.jog(direction * 1e-3 * step_mm)

        return cb

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        """Ordered by viser (async): record the pose only; never block the event loop."""
        try:
            cid = event.client_id
            with self._drag_lock:
                if self.dragging and cid != self._drag_client:
                    return  # one hand on the gizmo at a time
                if cid is not None and self.gate.verdict(cid, Right.DRIVE) is not True:
                    if self.dragging:  # the seat went elsewhere mid-drag
                        self._drop_locked()
                    self.gate.allows(cid, Right.DRIVE)  # tells the browser why
                    return  # the refresh loop puts the gizmo back at the gripper
                if event.phase == "start":
                    self.dragging = True
                    self.drags += 1
                    self._drag_client = cid
                if not self.dragging:
                    return  # a refused drag, or a late update after the drag was dropped
                pose = (np.array(event.target.position), np.array(event.target.wxyz))
            if event.phase == "start":
                self.take_over()
            with self._drag_lock:
                if not self.dragging or self._drag_client != cid:
                    return  # dropped meanwhile (seat change, disconnect)
                self.driver.set_target(*pose)
                if event.phase == "end":
                    self.driver.end_drag()
                    self.dragging = False
                    self._drag_client = None
        except Exception as e:
            log.exception("teleop gizmo update failed")
            self._notify("error", f"teleop: {e}")

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        """The browser holding the gizmo left: drop its target (others' drags go on)."""
        if client.client_id == self._drag_client:
            self.drop_drag()

    def _on_seat_change(self, old: int | None, new: int | None) -> None:
        """The driving seat changed: a drag by a browser that may no longer drive is dropped."""
        holder = self._drag_client
        if holder is not None and self.gate.verdict(holder, Right.DRIVE) is not True:
            log.info("teleop: browser %s lost the seat mid-drag; the drag is dropped", holder)
            self.drop_drag()

    def drop_drag(self) -> None:
        """End any drag now and stop following its target (the arm holds where it is)."""
        with self._drag_lock:
            self._drop_locked()

    def _drop_locked(self) -> None:
        self.dragging = False
        self._drag_client = None
        self.drops += 1
        self.driver.release()  # never follow a target nobody is holding

    # ---- refresh ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._loop.start()

    def stop(self) -> None:
        self._loop.stop()

    def refresh(self) -> None:
        """Keep the gizmo at the TCP while nobody drags it, and the gripper slider in sync."""
        if self.dragging:
            return
        pos, wxyz = self.fk.pose(self.sim.latest().qpos)
        if np.linalg.norm(np.asarray(self.gizmo.position) - pos) > 5e-4 or np.any(
            np.abs(np.asarray(self.gizmo.wxyz) - wxyz) > 1e-3
        ):
            with self.server.atomic():
                self.gizmo.position = pos
                self.gizmo.wxyz = wxyz
        if self.active:
            g = self.driver.status().gripper
            if abs(self.gripper.value - g) > 0.5:
                self.gripper.value = g
