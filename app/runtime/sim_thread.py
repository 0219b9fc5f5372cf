"""`SimThread`: the one thread that owns the sim's `MjData` and paces the 30 Hz control tick.

Everyone else talks to it through typed commands (`submit`) and reads immutable snapshots
(`latest`). Each tick: apply pending commands, ask the active driver for an arm target (SO-100
units, or None to hold), step the physics one control period, publish a snapshot. It never
renders and never touches viser. Times are wall-clock seconds unless named `sim_`.

It survives anything a command, a driver or a listener does: a command that raises is reported
and skipped; a driver that raises or returns a target that is not 6 finite numbers is detached
(the arm holds its last target); a physics step that fails is reported and the arm holds (the
scene is reset with its seed if the state is no longer finite); a snapshot listener that raises
is reported. Reports go to `on_event` at most once per `REPORT_EVERY_S` for the same text
(`errors` counts them all), and the loop goes on.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scenes.env import SimSnapshot, SimUnstableError, TabletopEnv
from scenes.tabletop import CONTROL_HZ

log = logging.getLogger(__name__)

REPORT_EVERY_S = 2.0  # [s] the same error is reported to `on_event` at most this often


# ---- commands -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Reset:
    seed: int


@dataclass(frozen=True)
class SetPaused:
    paused: bool


@dataclass(frozen=True)
class Call:
    """Run `fn(env)` on the sim thread (for drivers that must touch the env, e.g. IK setup)."""

    fn: Callable[[TabletopEnv], None]


Command = Reset | SetPaused | Call


class Driver(Protocol):
    """Decides the arm target each control tick (policy client, teleop, ...)."""

    def next_target(self, env: TabletopEnv) -> np.ndarray | None:
        """Target (6,) SO-100 units for this tick, or None to hold the last one."""
        ...

    def on_reset(self, env: TabletopEnv) -> None: ...


@dataclass(frozen=True)
class SimStats:
    sim_time: float  # [s] since the last reset
    ticks: int  # control ticks run since start
    late_ticks: int  # ticks that finished after their deadline
    rtf: float  # sim seconds per wall second, over the last ~2 s
    tick_ms_p95: float  # [ms] 95th percentile of a tick's work
    paused: bool


@dataclass(frozen=True)
class SimEvent:
    level: str  # "info" | "warning" | "error"
    text: str


class SimThread(threading.Thread):
    """Owns a `TabletopEnv`; steps it at `control_hz` in wall-clock time."""

    def __init__(
        self,
        env: TabletopEnv,
        control_hz: int = CONTROL_HZ,
        on_event: Callable[[SimEvent], None] | None = None,
    ) -> None:
        super().__init__(name="sim", daemon=True)
        self.env = env
        self.period = 1.0 / control_hz  # [s]
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._halt = threading.Event()
        self._paused = False
        self._driver: Driver | None = None
        self._on_event = on_event or (lambda e: log.info("%s: %s", e.level, e.text))
        self._latest = env.snapshot()
        self._ticks = 0
        self._late = 0
        self._work_ms: deque[float] = deque(maxlen=300)
        self._rtf_window: deque[tuple[float, float]] = deque(maxlen=61)  # (wall, sim)
        self._sim_total = 0.0
        self._snapshot_listeners: list[Callable[[SimSnapshot], None]] = []
        self.error: BaseException | None = None  # what stopped the thread, if anything did
        self.errors = 0  # errors survived (commands, drivers, steps, listeners)
        self._reported: dict[str, float] = {}  # text -> when last reported [s]

    # ---- API for other threads ------------------------------------------------------------
    def submit(self, cmd: Command) -> None:
        self._commands.put(cmd)

    def set_driver(self, driver: Driver | None) -> None:
        """Swap the active driver (takes effect at the next tick)."""
        self._driver = driver

    @property
    def driver(self) -> Driver | None:
        return self._driver

    def latest(self) -> SimSnapshot:
        return self._latest

    def add_snapshot_listener(self, fn: Callable[[SimSnapshot], None]) -> None:
        """`fn(snapshot)` runs on the sim thread after every tick: keep it O(microseconds)."""
        self._snapshot_listeners.append(fn)

    def stats(self) -> SimStats:
        w = list(self._rtf_window)
        rtf = (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0]) if len(w) > 1 else 0.0
        ms = sorted(self._work_ms)
        p95 = ms[int(0.95 * (len(ms) - 1))] if ms else 0.0
        return SimStats(
            sim_time=self._latest.time,
            ticks=self._ticks,
            late_ticks=self._late,
            rtf=rtf,
            tick_ms_p95=p95,
            paused=self._paused,
        )

    def stop(self) -> None:
        self._halt.set()

    # ---- the loop ---------------------------------------------------------------------------
    def run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # report, then die visibly
            self.error = e
            log.exception("sim thread crashed")
            self._on_event(SimEvent("error", f"the simulation stopped: {e!r}"))
            raise

    def _loop(self) -> None:
        deadline = time.perf_counter()
        while not self._halt.is_set():
            start = time.perf_counter()
            try:
                self._apply_commands()
                if not self._paused:
                    self._tick()
            except Exception as e:  # anything not caught closer to its cause
                self._report("error", f"control tick failed, the arm holds: {e!r}", e)
            end = time.perf_counter()
            self._work_ms.append(1e3 * (end - start))
            deadline += self.period
            if end > deadline:
                self._late += 1
                if end > deadline + 5 * self.period:  # far behind: resync, don't burst
                    deadline = end
            self._rtf_window.append((end, self._sim_total))
            self._ticks += 1
            delay = deadline - time.perf_counter()
            if delay > 0:
                self._halt.wait(delay)

    def _apply_commands(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(cmd)
            except Exception as e:  # a bad command is skipped; the arm holds
                self._report("error", f"{type(cmd).__name__} failed, the arm holds: {e}", e)

    def _apply(self, cmd: Command) -> None:
        match cmd:
            case Reset(seed=seed):
                self.env.reset(seed)
                if self._driver is not None:
                    self._driver.on_reset(self.env)
                self._publish()
            case SetPaused(paused=p):
                self._paused = bool(p)
            case Call(fn=fn):
                fn(self.env)
            case _:
                raise TypeError(f"not a sim command: {cmd!r}")

    def _tick(self) -> None:
        target = None
        driver = self._driver
        if driver is not None:
            try:
                target = driver.next_target(self.env)
                if target is not None:
                    target = np.asarray(target, dtype=np.float64)
                    if target.shape != (6,) or not np.all(np.isfinite(target)):
                        raise ValueError(f"target {target!r} is not 6 finite SO-100 values")
            except Exception as e:  # a broken driver must not stop the physics
                target = None
                if self._driver is driver:
                    self._driver = None
                self._report("error", f"control stopped, the arm holds: {e}", e)
        try:
            self.env.step(target)
        except SimUnstableError as e:
            self._report("warning", str(e))
            self._driver_reset()
        except Exception as e:  # MuJoCo or the env failed: hold, and recover if need be
            if not (
                np.all(np.isfinite(self.env.data.qpos)) and np.all(np.isfinite(self.env.data.qvel))
            ):
                self.env.reset(self.env.seed)
                self._driver_reset()
            self._report("error", f"physics step failed, the arm holds: {e}", e)
        self._sim_total += self.period
        self._publish()

    def _driver_reset(self) -> None:
        if self._driver is not None:
            try:
                self._driver.on_reset(self.env)
            except Exception as e:
                self._driver = None
                self._report("error", f"control stopped, the arm holds: {e}", e)

    def _publish(self) -> None:
        snap = self.env.snapshot()
        self._latest = snap
        for fn in list(self._snapshot_listeners):
            try:
                fn(snap)
            except Exception as e:  # a broken listener must not stop the physics
                self._report("error", f"a snapshot listener failed: {e}", e)

    def _report(self, level: str, text: str, exc: BaseException | None = None) -> None:
        """Log (with the traceback) and tell `on_event`, the same text at most once per
        `REPORT_EVERY_S`; never raises."""
        if level == "error":
            self.errors += 1
        now = time.monotonic()
        if now - self._reported.get(text, -REPORT_EVERY_S) < REPORT_EVERY_S:
            return
        self._reported[text] = now
        if len(self._reported) > 100:
            self._reported = {t: w for t, w in self._reported.items() if now - w < REPORT_EVERY_S}
        log.log(logging.ERROR if level == "error" else logging.WARNING, "%s", text, exc_info=exc)
        try:
            self._on_event(SimEvent(level, text))
        except Exception:
            log.exception("reporting a sim event failed")
