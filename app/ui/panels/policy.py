"""The instruction panel: run/stop, the action queue gauge, counters, live plots, and the
planned end-effector path drawn ahead of the arm.

Refreshes at `rate_hz` on its own thread from the controller's status copy; the planned path
is the forward kinematics of the queued joint targets (one colour per chunk), the executed
path is the measured tool centre point over the last few seconds, fading with age.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable

import mujoco
import numpy as np
import viser
import viser.uplot

from app.classroom.checks import Refused, finite_in
from app.classroom.gate import Gate
from app.classroom.roles import NotAllowed, Right
from app.limits import INSTRUCTION_MAX_CHARS, LATENCY_MAX_S
from app.runtime.policy_runtime import InstructionRefused, PolicyRuntime
from app.runtime.sim_thread import SimThread
from app.ui.refresh import RefreshLoop
from app.ui.text import md_escape
from policy.runtime.controller import ControllerStatus
from policy.runtime.queue import AGGREGATE_FUNCTIONS
from scenes.so100 import so100_to_sim
from scenes.tabletop import ARM_JOINTS, TCP_SITE

log = logging.getLogger(__name__)

CHUNK_COLORS = np.array(
    [[232, 100, 20], [30, 120, 220], [40, 170, 80], [170, 60, 200], [220, 180, 20]], np.uint8
)
PLOT_WINDOW = 300  # samples kept in the live plot
EXECUTED_WINDOW = 120  # control ticks of executed path drawn


class PathFK:
    """TCP positions [m] for arm joint targets in SO-100 units (own MjData; one thread)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self._qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._site = model.site(TCP_SITE).id

    def tcp(self, actions: np.ndarray) -> np.ndarray:
        """(N, 6) SO-100 targets -> (N, 3) TCP positions."""
        q = so100_to_sim(actions)
        out = np.empty((len(actions), 3))
        for i, qi in enumerate(q):
            self.data.qpos[self._qadr] = qi
            mujoco.mj_kinematics(self.model, self.data)
            out[i] = self.data.site_xpos[self._site]
        return out


def overlaps_label(aggregate: str) -> str:
    """What the counters call the queued timesteps a new chunk overlapped: under
    `latest_only` the new action replaces the queued one, every other function combines them."""
    return "overlaps replaced" if aggregate == "latest_only" else "overlaps aggregated"


def gauge_html(queue: int, chunk: int, g: float, state: str) -> str:
    """The queue gauge: actions left against the chunk size, with the refill line at g."""
    frac = min(1.0, queue / chunk) if chunk else 0.0
    color = "#2f9e44" if frac > g else ("#f08c00" if queue > 0 else "#e03131")
    if state != "running":
        color = "#868e96"
    return (
        '<div style="font-size:12px;margin:2px 0 6px 0">'
        f"<div>action queue <b>{queue}</b> / {chunk} · refill below g = {g:.2f} · {state}</div>"
        '<div style="position:relative;height:16px;background:#e9ecef;border-radius:4px">'
        f'<div style="width:{100 * frac:.1f}%;height:100%;background:{color};'
        'border-radius:4px"></div>'
        f'<div title="g" style="position:absolute;left:{100 * g:.1f}%;top:-3px;width:2px;'
        'height:22px;background:#212529"></div></div></div>'
    )


class PolicyPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        sim: SimThread,
        runtime: PolicyRuntime,
        on_run: Callable[[], None],
        notify: Callable[[str, str], None],
        rate_hz: float = 5.0,
        gate: Gate | None = None,
    ) -> None:
        """`gate` decides which browsers may drive (default: everyone)."""
        self.server, self.sim, self.runtime = server, sim, runtime
        self.gate = gate or Gate.open(server)
        self._on_run, self._notify = on_run, notify
        self.fk = PathFK(sim.env.model)
        self._t0 = time.perf_counter()
        self._plot: deque[tuple[float, float, float]] = deque(maxlen=PLOT_WINDOW)
        self._executed: deque[np.ndarray] = deque(maxlen=EXECUTED_WINDOW)
        self._last_error: str | None = None
        self._settings_of: object = runtime.policy  # the policy the async widgets show
        # The message is two lines: the run's state, and the last refused instruction (if any
        # since that run started). Separate, so the previous run's "Done" never hides a refusal.
        self._run_line, self._refusal_line = "", ""
        self._build()
        self._loop = RefreshLoop("policy-panel", rate_hz, self.refresh)

    # ---- GUI -----------------------------------------------------------------------------------
    def _build(self) -> None:
        with self.server.gui.add_folder("Instruction"):
            self._build_instruction()
            self._build_queue_views()
        with self.server.gui.add_folder("Async inference", expand_by_default=False):
            self._build_async_settings()
        self._build_paths()

    def _build_instruction(self) -> None:
        """The instruction box with Run (Enter submits the form too), Stop, the message line."""
        gui, gate = self.server.gui, self.gate
        with gui.add_form(None) as form:
            self.text = gui.add_text("Instruction", "put the red cube in the bin")
            self.run_button = gui.add_button("Run", hint="Enter also runs")
        gate.value(self.text, Right.DRIVE, max_len=INSTRUCTION_MAX_CHARS)

        def run_clicked(event: viser.GuiEvent) -> None:
            self._submit(event.client_id)
            form.submit()  # clears the browsers' "edited" marks; ignored below

        gate.button(self.run_button, Right.DRIVE, run_clicked)

        form.on_submit(
            gate.on(Right.DRIVE, lambda e: e.client_id is None or self._submit(e.client_id))
        )
        self.stop_button = gui.add_button("Stop", color="red", hint="Drop the queue; hold")
        gate.button(self.stop_button, Right.DRIVE, lambda _: self.runtime.stop())
        self.message = gui.add_markdown("")

    def _build_queue_views(self) -> None:
        """The queue gauge, the counters and the queue / latency plot."""
        gui = self.server.gui
        g = self.runtime.controller.config.threshold
        self.gauge = gui.add_html(gauge_html(0, self.runtime.policy.chunk_size, g, "idle"))
        self.counters = gui.add_markdown("")
        self.plot = gui.add_uplot(
            data=(np.zeros(2), np.zeros(2), np.zeros(2)),
            series=(
                viser.uplot.Series(label="time [s]"),
                viser.uplot.Series(label="queue [actions]", stroke="#e8641a", width=2),
                viser.uplot.Series(label="latency [ms]", stroke="#1e78dc", width=2, scale="ms"),
            ),
            scales={
                "x": viser.uplot.Scale(time=False, auto=True),
                "y": viser.uplot.Scale(auto=True),
                "ms": viser.uplot.Scale(auto=True),
            },
            title="queue and inference latency",
            aspect=2.0,
        )

    def _build_async_settings(self) -> None:
        """Threshold g, the aggregate function and the added latency [s]."""
        gui, gate = self.server.gui, self.gate
        cfg = self.runtime.controller.config
        self.g_slider = gui.add_slider(
            "threshold g",
            min=0.0,
            max=1.0,
            step=0.05,
            initial_value=cfg.threshold,
            hint="Request the next chunk when queue / chunk <= g; 0 = synchronous",
        )
        gate.value(
            self.g_slider,
            Right.DRIVE,
            self._checked(lambda v: self.runtime.controller.set_threshold(v), 0.0, 1.0),
        )
        self.agg = gui.add_dropdown(
            "aggregate",
            options=tuple(AGGREGATE_FUNCTIONS),
            initial_value=cfg.aggregate,
            hint="How overlapping chunks are merged",
        )
        gate.value(
            self.agg,
            Right.DRIVE,
            lambda e: self.runtime.controller.set_aggregate(self._aggregate(e)),
        )
        self.latency = gui.add_slider(
            "added latency [s]",
            min=0.0,
            max=LATENCY_MAX_S,
            step=0.1,
            initial_value=0.0,
            hint="Extra compute time per chunk, to see what slow inference does",
        )
        gate.value(
            self.latency,
            Right.DRIVE,
            self._checked(lambda v: self.runtime.set_latency(v), 0.0, LATENCY_MAX_S),
        )

    def _checked(self, use: Callable[[float], None], lo: float, hi: float):
        """An input callback that passes `use` the last accepted value, checked again to be a
        finite number in [lo, hi] (a bad one is refused with a message, never used)."""

        def cb(event: viser.GuiEvent) -> None:
            try:
                value = finite_in(self.gate.read(event.target), lo, hi)
            except Refused as e:
                self.gate.tell(event.client_id, f"{event.target.label}: {e.reason}")
                return
            use(value)

        return cb

    def _aggregate(self, event: viser.GuiEvent) -> str:
        name = self.gate.read(event.target)
        if name not in AGGREGATE_FUNCTIONS:
            raise ValueError(f"unknown aggregate {name!r}; one of {list(AGGREGATE_FUNCTIONS)}")
        return name

    def _build_paths(self) -> None:
        """The planned path ahead of the gripper and the executed trail, in the 3D scene."""
        scene = self.server.scene
        empty = np.zeros((1, 2, 3), dtype=np.float32)
        self.path = scene.add_line_segments(
            "/plan/queued",
            empty,
            (232, 100, 20),
            thickness=4.0,
            thickness_units="screen",
            visible=False,
        )
        self.trail = scene.add_line_segments(
            "/plan/executed",
            empty,
            (150, 150, 150),
            thickness=3.0,
            thickness_units="screen",
            visible=False,
        )

    def _submit(self, client_id: int | None) -> None:
        """Run the instruction in the box for browser `client_id` (limits checked per browser)."""
        typed = self.gate.read(self.text)
        try:
            self.gate.access.check_instruction(client_id, typed)
            text = self.runtime.run(typed)
        except NotAllowed as e:
            self.gate.tell(client_id, str(e))
            return
        except (InstructionRefused, ValueError) as e:
            self._show(refusal=f"**Not run:** {md_escape(e)}")
            self._notify("warning", str(e))
            return
        self._show(run=f"**Running:** {md_escape(text)}", refusal="")
        self._on_run()

    def _show(self, run: str | None = None, refusal: str | None = None) -> None:
        """Set the message's run line and/or refusal line (markdown, already escaped)."""
        if run is not None:
            self._run_line = run
        if refusal is not None:
            self._refusal_line = refusal
        lines = [line for line in (self._run_line, self._refusal_line) if line]
        self.message.content = "  \n".join(lines)

    # ---- refresh ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._loop.start()

    def stop(self) -> None:
        self._loop.stop()

    def refresh(self) -> None:
        st = self.runtime.status()
        snap = self.sim.latest()
        with self.server.atomic():
            self.gauge.content = gauge_html(st.queue_size, st.chunk_size, st.threshold, st.state)
            self._show_settings_of_a_new_policy(st)
            lat = "–" if np.isnan(st.latency_mean_s) else f"{1e3 * st.latency_mean_s:.0f} ms"
            p95 = "–" if np.isnan(st.latency_p95_s) else f"{1e3 * st.latency_p95_s:.0f} ms"
            speed = getattr(self.runtime.policy, "speed_status", None)  # SmolVLA: fast path
            noise = getattr(self.runtime.policy, "noise_scale", None)  # SmolVLA: its card's
            self.counters.content = (
                f"chunks received **{st.chunks_received}** · latency mean **{lat}**, "
                f"p95 **{p95}** · idle ticks **{st.idle_ticks}** · {overlaps_label(st.aggregate)} "
                f"**{st.overlaps_aggregated}** · policy **{md_escape(self.runtime.policy.name)}**"
                + (f" · inference: {md_escape(speed())}" if callable(speed) else "")
                + (f" · noise scale {noise:g}" if isinstance(noise, float) else "")
            )
            if st.state == "error" and st.error != self._last_error:
                line = md_escape(st.error_line)
                self._show(run=f"**Policy error, the arm holds:** {line}")
                self._notify("error", f"policy error, the arm holds: {st.error_line}")
            elif st.state == "done" and self._last_error != "done":
                self._show(run=f"**Done:** {md_escape(st.instruction)}")
            self._last_error = st.error if st.state == "error" else st.state
            t = time.perf_counter() - self._t0
            lat_ms = 1e3 * st.latency_mean_s if not np.isnan(st.latency_mean_s) else 0.0
            self._plot.append((t, float(st.queue_size), lat_ms))
            x, q, lm = (np.array(v) for v in zip(*self._plot, strict=True))
            self.plot.data = (x, q, lm)
            self._draw_paths(snap.tcp)

    def _show_settings_of_a_new_policy(self, st: ControllerStatus) -> None:
        """After a swap, g and the aggregate may be the new policy's own
        (`PolicyRuntime.swap_policy`): the widgets show them. Only then, never against a drag
        in progress."""
        if self.runtime.policy is self._settings_of:
            return
        self._settings_of = self.runtime.policy
        self.g_slider.value = st.threshold
        self.agg.value = st.aggregate

    def _draw_paths(self, tcp: np.ndarray) -> None:
        self._executed.append(tcp.copy())
        _, actions, ids = self.runtime.controller.planned()
        if len(actions) >= 1:
            pts = np.vstack([tcp[None], self.fk.tcp(actions)])  # (n + 1, 3)
            seg = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)  # (n, 2, 3)
            col = CHUNK_COLORS[ids % len(CHUNK_COLORS)]  # (n, 3)
            self.path.points = seg
            self.path.colors = np.repeat(col[:, None, :], 2, axis=1)
            self.path.visible = True
        else:
            self.path.visible = False
        trail = np.array(self._executed)
        if len(trail) >= 2:
            seg = np.stack([trail[:-1], trail[1:]], axis=1).astype(np.float32)
            age = np.linspace(0.0, 1.0, len(seg))[:, None]  # 0 oldest .. 1 newest
            col = (235 - 135 * age).astype(np.uint8).repeat(3, axis=1)  # light -> dark grey
            self.trail.points = seg
            self.trail.colors = np.repeat(col[:, None, :], 2, axis=1)
            self.trail.visible = True
