"""`Playground`: builds the Viser server, the sim thread, the scene stream, the camera feed and
the control panel, and wires them together. This is the composition root of the app."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from app.classroom.checks import Refused, finite_in
from app.classroom.gate import Gate, is_loopback
from app.classroom.inbound import InboundFilter
from app.classroom.origin import OriginCheck
from app.classroom.roles import AccessConfig, AccessControl, Right
from app.limits import TEXT_INPUT_MAX_CHARS
from app.runtime.drivers import JointTargetDriver
from app.runtime.policies import load_policy
from app.runtime.policy_runtime import PolicyRuntime
from app.runtime.recorder import Recorder
from app.runtime.sim_thread import Reset, SetPaused, SimEvent, SimThread
from app.runtime.teleop import TeleopDriver
from app.ui import web_assets
from app.ui.camera_feed import CameraFeed
from app.ui.framing import frame_workspace
from app.ui.panels.control import ControlPanel
from app.ui.panels.finetune import FinetunePanel
from app.ui.panels.policy import PolicyPanel
from app.ui.panels.record import RecordPanel
from app.ui.panels.teleop import TeleopPanel
from app.ui.refresh import RefreshLoop
from app.ui.scene_stream import SceneStreamer
from app.ui.text import md_escape, plain
from policy.runtime.controller import AsyncConfig, recommended_async
from scenes.env import TabletopEnv
from scenes.so100 import MOTOR_NAMES, so100_limits

log = logging.getLogger(__name__)

LEVEL_COLOR = {"info": "blue", "warning": "yellow", "error": "red"}


@dataclass(frozen=True)
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    data_dir: Path = Path("data")
    seed: int = 0
    policy: str = "scripted"  # scripted | tiny | checkpoint path | Hub id
    policy_server: str | None = None  # HOST:PORT of lerobot's policy server
    trust_policy_server: bool = False
    inference: str = "fast"  # SmolVLA: fast (default) | stock | a preset name
    camera_hz: float = 4.0  # [Hz] UI camera feed rate
    verbose: bool = False  # viser's own logging
    teacher_passcode: str | None = None  # None on loopback: one local user with every right
    idle_timeout_s: float = 120.0  # [s] a driver's seat is freed after this without driving
    allow_origins: tuple[str, ...] = ()  # websocket Origins accepted besides this server's


class Playground:
    """One running app: call `start()`, then read `url`; `stop()` frees the port."""

    def __init__(self, config: ServeConfig) -> None:
        self.config = config
        self._seed = config.seed
        self.env = TabletopEnv()
        self.env.reset(config.seed)
        policy = load_policy(
            config.policy,
            self.env.model,
            policy_server=config.policy_server,
            trust_policy_server=config.trust_policy_server,
            inference=config.inference,
        )
        self.sim = SimThread(self.env, on_event=self.notify)
        self.joints = JointTargetDriver()
        self.sim.set_driver(self.joints)
        self.runtime = PolicyRuntime(
            self.env.model,
            policy,
            recommended_async(policy) or AsyncConfig(),
            on_images=self._show_policy_images,
        )
        self.teleop = TeleopDriver(self.env.model)
        self.recorder = Recorder(self.sim, config.data_dir)
        self._build_server()
        self._build_header()
        self._build_panels()
        self._build_views()
        self._status_loop = RefreshLoop("status-line", 2.0, self._update_status)
        self.server.on_client_connect(lambda _: self._update_status())  # counted at first paint

    def _build_server(self) -> None:
        """The viser server with, before any GUI exists, the Origin check and the inbound
        filter (every browser message is checked before viser applies it); its theme and
        framing, the roles and the 3D scene stream."""
        config = self.config
        self.server = viser.ViserServer(
            host=config.host, port=config.port, label="SmolVLA Playground", verbose=config.verbose
        )
        self.origin = OriginCheck.install(
            self.server, bind_host=config.host, allow=config.allow_origins
        )
        self.inbound = InboundFilter.install(self.server, max_len=TEXT_INPUT_MAX_CHARS)
        self.server.gui.configure_theme(**web_assets.theme())
        self.server.gui.main_panel.dock_right()  # the control panel docked at the right edge
        self.access = AccessControl(
            AccessConfig(
                passcode=config.teacher_passcode,
                loopback=is_loopback(config.host),
                idle_timeout_s=config.idle_timeout_s,
            )
        )
        self.gate = Gate(self.server, self.access, self.inbound)
        # an input nobody registered needs the driving seat; every refusal is told
        self.inbound.allow = self.gate.allow_for(Right.DRIVE)
        self.inbound.on_reject = self.gate.rejected
        frame_workspace(self.server.initial_camera)  # the arm, cubes, bin and zones fill the view
        self.streamer = SceneStreamer(self.server, self.env.model, self.sim)

    def _say(self, level: str, text: str) -> None:
        """`notify` for the panels: (level, text) -> every browser and the log."""
        self.notify(SimEvent(level, text))

    def _build_panels(self) -> None:
        """The instruction, teleop, record and finetune panels, in the order they appear."""
        self.panel = PolicyPanel(
            self.server,
            self.sim,
            self.runtime,
            on_run=lambda: self.sim.set_driver(self.runtime.driver),
            notify=self._say,
            gate=self.gate,
        )
        self.teleop_panel = TeleopPanel(
            self.server,
            self.sim,
            self.runtime,
            self.teleop,
            self.last_instruction,
            self._say,
            gate=self.gate,
        )
        self.record_panel = RecordPanel(
            self.server,
            self.recorder,
            self.streamer.meshes,
            self.last_instruction,
            on_datasets_changed=self._datasets_changed,
            notify=self._say,
            gate=self.gate,
            in_use=lambda name: self.finetune_panel.datasets_in_use(name),
        )
        self.finetune_panel = FinetunePanel(
            self.server,
            self.runtime,
            self.config.data_dir,
            self._say,
            gate=self.gate,
            inference=self.config.inference,
        )

    def _datasets_changed(self) -> None:
        """A dataset was saved into or trashed: the Finetune panel's lists follow at once."""
        self.finetune_panel.refresh()

    # ---- lifecycle ----------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.config.host
        shown = "localhost" if host in ("127.0.0.1", "localhost") else host
        if ":" in shown:
            shown = f"[{shown}]"
        return f"http://{shown}:{self.port}"

    def start(self) -> None:
        self.sim.start()
        self.streamer.start()
        self.cameras.start()
        self.panel.start()
        self.teleop_panel.start()
        self.record_panel.start_thread()
        self.control.start()
        self._status_loop.start()

    def stop(self) -> None:
        self._status_loop.stop()
        job = self.finetune_panel.job
        if job is not None and job.progress().state == "running":
            job.cancel()  # never leave a training subprocess behind
        self.panel.stop()
        self.control.stop()
        self.teleop_panel.stop()
        self.record_panel.stop_thread()
        self.runtime.close()
        self.cameras.stop()
        self.streamer.stop()
        self.sim.stop()
        self.sim.join(timeout=2.0)
        self.server.stop()

    # ---- messages to every browser -----------------------------------------------------------
    def notify(self, event: SimEvent) -> None:
        """`event` to the log and, as text (`app.ui.text.plain`), to every browser."""
        level = event.level if event.level in LEVEL_COLOR else "error"
        getattr(log, level)("%s", event.text)
        body = plain(event.text)
        for client in self.server.get_clients().values():
            try:  # called from the sim thread too: a failed notice must never stop it
                client.add_notification(
                    level.capitalize(),
                    body,
                    auto_close_seconds=8.0,
                    color=LEVEL_COLOR.get(event.level),
                )
            except Exception:
                log.exception("notification to browser %d failed", client.client_id)

    # ---- GUI -----------------------------------------------------------------------------------
    def _build_header(self) -> None:
        gui = self.server.gui
        with gui.add_folder("About", expand_by_default=False):
            gui.add_markdown(web_assets.read_text("help.md"))
        self.status = gui.add_markdown("starting...")
        self.control = ControlPanel(
            self.server,
            self.gate,
            order=self.status.order + 0.5,  # each browser's Control folder under the status
            address_of=self.origin.address,
        )
        view = gui.add_button("Reset view", hint="Your camera back on the workspace")
        self.gate.button(view, None, self._reset_view)  # each browser its own camera
        reset = gui.add_button("Reset", hint="New seed: cubes placed anew, arm at home")
        self.pause = gui.add_button("Pause", hint="Freeze / resume the physics")
        self.gate.button(reset, Right.TEACH, lambda _: self.reset())
        self.gate.button(self.pause, Right.DRIVE, lambda _: self.toggle_pause())

    def _build_views(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Cameras"):
            blank = np.zeros((256, 512, 3), dtype=np.uint8)
            self.cam_image = gui.add_image(
                blank, label="top (camera1) | wrist (camera2)", format="jpeg", jpeg_quality=80
            )
            self.cam_status = gui.add_markdown("")
        self.cameras = CameraFeed(
            self.env.model,
            self.sim,
            on_frame=self._on_camera_frame,
            on_error=self._on_camera_error,
            rate_hz=self.config.camera_hz,
            running=lambda: self.runtime.status().state == "running",
            watched=lambda: bool(self.server.get_clients()),
        )
        with gui.add_folder("Joints", expand_by_default=False):
            lim = so100_limits()
            now = self.env.joints()
            self.sliders = []
            self._slider_range = [(float(np.floor(lo)), float(np.ceil(hi))) for lo, hi in lim]
            for i, motor in enumerate(MOTOR_NAMES):
                unit = "0..100" if motor == "gripper" else "deg"
                s = gui.add_slider(
                    f"{motor} [{unit}]",
                    min=float(np.floor(lim[i, 0])),
                    max=float(np.ceil(lim[i, 1])),
                    step=0.5,
                    initial_value=float(np.round(now[i], 1)),
                )
                self.gate.value(s, Right.DRIVE, self._slider_cb(i))
                self.sliders.append(s)

    def _slider_cb(self, index: int):
        def cb(event: viser.GuiEvent) -> None:
            if event.client is None:  # set from Python (e.g. a reset), not by a person
                return
            try:  # the inbound filter checked it; a number is checked again where it is used
                value = finite_in(self.gate.read(event.target), *self._slider_range[index])
            except Refused as e:
                self.gate.tell(event.client_id, f"{event.target.label}: {e.reason}")
                return
            self.take_over()
            self.joints.set_joint(index, value, self.sim.latest().target)

        return cb

    def last_instruction(self) -> str:
        """The instruction last run (or the one typed in the instruction box)."""
        return self.runtime.status().instruction or self.gate.read(self.panel.text)

    def take_over(self) -> None:
        """Manual control from now: the policy run stops, the arm holds where it is."""
        if self.sim.driver is not self.joints:
            self.runtime.stop()
            self.joints.set(self.sim.latest().target)
            self.sim.set_driver(self.joints)

    def reset(self, seed: int | None = None) -> None:
        self._seed = self._seed + 1 if seed is None else seed
        self.sim.submit(Reset(self._seed))

    def toggle_pause(self) -> None:
        paused = not self.sim.stats().paused
        self.sim.submit(SetPaused(paused))
        self.pause.label = "Resume" if paused else "Pause"

    def _reset_view(self, event: viser.GuiEvent) -> None:
        """Point the clicking browser's camera at the workspace (`app.ui.framing`)."""
        if event.client is not None:
            frame_workspace(event.client.camera)

    def _show_policy_images(self, images: dict[str, np.ndarray]) -> None:
        """The frames the policy was given, shown instead of rendering the scene again."""
        self.cameras.show(images)

    def _on_camera_frame(self, images: dict[str, np.ndarray]) -> None:
        self.cam_image.image = np.concatenate([images["top"], images["wrist"]], axis=1)

    def _on_camera_error(self, message: str) -> None:
        self.cam_status.content = f"**Camera images unavailable:** {md_escape(message)}"
        self.notify(SimEvent("error", message))

    def status_text(self) -> str:
        s = self.sim.stats()
        n = len(self.server.get_clients())
        state = "paused" if s.paused else "running"
        driver = {id(self.runtime.driver): "policy", id(self.teleop): "teleop"}.get(
            id(self.sim.driver), "manual"
        )
        return (
            f"**sim** {s.sim_time:6.1f} s · **real-time factor** {s.rtf:4.2f} · "
            f"**late ticks** {s.late_ticks} / {s.ticks} · **browsers** {n} · "
            f"seed {self.env.seed} · {state} · control: {driver}"
            + ("" if self.access.open_access else f" · **driving:** {self.control.driving_now()}")
        )

    def _update_status(self) -> None:
        self.status.content = self.status_text()
