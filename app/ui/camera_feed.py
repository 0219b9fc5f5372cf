"""Camera images for the UI: `top` and `wrist` rendered off the control thread at a few Hz.

The renderer (and its GL context) lives on this feed's own thread. Each frame renders the
sim's latest snapshot and hands the images to `on_frame`; if offscreen rendering is impossible
the feed calls `on_error` once with the reason and stops.

While a policy runs, its worker renders the same cameras for every request; `show(images)`
passes those to `on_frame` too, and the feed renders nothing of its own while `running()` says
the policy still runs (up to `max_hold_s` [s] after the last shown frame, in case frames stop
coming). The browser then shows what the policy saw, and the
cores go to inference: at 4 Hz the feed's own renders took about half a core (software EGL),
and a full-size SmolVLA chunk in the app took 1.5x as long with them (benchmarks/README.md,
"The app's queue").

With nobody looking (`watched()` false: no browser connected) the feed renders and shows
nothing: an idle server with no tab open spent 0.5-1 core on frames no one
received (benchmarks/README.md, "An idle server"). A tab that connects first sees the last
frame shown, then a fresh one within one period.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import mujoco
import numpy as np

from app.runtime.sim_thread import SimThread
from scenes.render import CameraRenderer

log = logging.getLogger(__name__)


class CameraFeed:
    def __init__(
        self,
        model: mujoco.MjModel,
        sim: SimThread,
        on_frame: Callable[[dict[str, np.ndarray]], None],
        on_error: Callable[[str], None],
        cameras: tuple[str, ...] = ("top", "wrist"),
        rate_hz: float = 4.0,
        size: int = 256,  # [px]
        running: Callable[[], bool] | None = None,
        max_hold_s: float = 30.0,
        watched: Callable[[], bool] | None = None,
    ) -> None:
        self.model, self.sim = model, sim
        self.on_frame, self.on_error = on_frame, on_error
        self.cameras = cameras
        self.period = 1.0 / rate_hz  # [s]
        self.size = size
        self.max_hold_s = max_hold_s
        self.running = running
        self.watched = watched  # None: always render
        self.frames = 0  # rendered by this feed
        self.shown = 0  # passed on from `show`
        self._shown_at = -float("inf")  # time.monotonic() of the last `show` [s]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera-feed", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop and wait for the thread, so its GL context is freed before the process exits."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def show(self, images: dict[str, np.ndarray]) -> None:
        """Show images rendered elsewhere (camera -> image), if they hold all this feed's
        cameras; the feed's own renders pause (see the module docstring). Any thread."""
        if not self._watched() or not all(c in images for c in self.cameras):
            return
        self.on_frame({c: images[c] for c in self.cameras})
        self._shown_at = time.monotonic()
        self.shown += 1

    def _borrowing(self) -> bool:
        since = time.monotonic() - self._shown_at  # [s]
        return self.running is not None and since < self.max_hold_s and self.running()

    def _watched(self) -> bool:
        return self.watched is None or self.watched()

    def _wanted(self) -> bool:
        """True when the feed should render a frame of its own now."""
        return self._watched() and not self._borrowing()

    def _run(self) -> None:
        try:
            renderer = CameraRenderer(self.model, self.size, self.size)
        except Exception as e:
            log.error("camera feed disabled: %s", e)
            self.on_error(str(e))
            return
        last_tick = -1
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                snap = self.sim.latest()
                if snap.tick != last_tick and self._wanted():
                    last_tick = snap.tick
                    images = renderer.render(snap.qpos, self.cameras)
                    try:
                        self.on_frame(images)
                    except Exception:  # showing one frame failed (viser): the feed goes on
                        log.exception("camera frame not shown")
                    self.frames += 1
                self._stop.wait(max(0.0, self.period - (time.perf_counter() - t0)))
        except Exception as e:
            log.exception("camera feed crashed")
            self.on_error(f"camera feed stopped: {e}")
        finally:
            renderer.close()
