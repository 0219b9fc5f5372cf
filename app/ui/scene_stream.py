"""The 3D scene in the browser: meshes sent once, body poses streamed at the control rate.

Runs its own publisher thread that reads the sim's latest snapshot at `rate_hz` and pushes the
poses of moving bodies inside one `server.atomic()` block. Node names: `/world/<body>` with
MuJoCo's `/` in body names replaced by `.` (e.g. `/world/so100.Upper_Arm`).
"""

from __future__ import annotations

import logging
import threading
import time

import mujoco
import numpy as np
import viser

from app.runtime.sim_thread import SimThread
from app.ui.meshes import BodyMesh, body_meshes, moving_bodies

log = logging.getLogger(__name__)


def node_name(body: str) -> str:
    return "/world/" + body.replace("/", ".")


def add_bodies(
    scene: viser.SceneApi,
    model: mujoco.MjModel,
    meshes: list[BodyMesh],
    root: str,
    pose0: tuple[np.ndarray, np.ndarray],
    bodies: list[int],
    opacity: float | None,
) -> dict[int, viser.FrameHandle]:
    """Frames `root + node_name(body)` at `pose0` = (xpos (nbody, 3) [m], xquat (nbody, 4)
    wxyz), each with its meshes, for `bodies`; the world's static geoms too when `opacity` is
    None (the live scene), not for a see-through copy (`opacity` in 0..1, the review ghost)."""
    frames = {}
    for b in bodies:
        name = root + node_name(model.body(b).name)
        frames[b] = scene.add_frame(name, show_axes=False, position=pose0[0][b], wxyz=pose0[1][b])
    for i, m in enumerate(meshes):
        if m.body_id not in frames and not (m.body_id == 0 and opacity is None):
            continue
        parent = root + ("/world/static" if m.body_id == 0 else node_name(m.body))
        r, g, b, a = m.rgba
        scene.add_mesh_simple(
            f"{parent}/mesh{i}",
            m.vertices,
            m.faces,
            color=(int(255 * r), int(255 * g), int(255 * b)),
            opacity=opacity if opacity is not None else (a if a < 1.0 else None),
            flat_shading=False,
        )
    return frames


class SceneStreamer:
    """Adds the model's meshes to `server.scene` and keeps their poses in sync with the sim."""

    def __init__(
        self, server: viser.ViserServer, model: mujoco.MjModel, sim: SimThread, rate_hz: int = 30
    ) -> None:
        self.server = server
        self.sim = sim
        self.period = 1.0 / rate_hz  # [s]
        self.meshes: list[BodyMesh] = body_meshes(model)
        self.mesh_bytes = sum(m.vertices.nbytes + m.faces.nbytes for m in self.meshes)
        self._moving = moving_bodies(model)
        self._frames: dict[int, viser.FrameHandle] = {}
        self._stop = threading.Event()
        self._last_tick = -1
        self.pushes = 0
        self._build(model)
        self._thread = threading.Thread(target=self._run, name="scene-stream", daemon=True)

    def _build(self, model: mujoco.MjModel) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/floor", width=2.0, height=2.0, position=(0.0, 0.0, -0.75))
        snap = self.sim.latest()
        bodies = list(range(1, model.nbody))
        self._frames = add_bodies(
            scene, model, self.meshes, "", (snap.xpos, snap.xquat), bodies, None
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def push(self) -> None:
        """Send the latest snapshot's body poses (one atomic update)."""
        snap = self.sim.latest()
        if snap.tick == self._last_tick and snap.tick != 0:
            return
        self._last_tick = snap.tick
        xpos, xquat = snap.xpos, snap.xquat
        with self.server.atomic():
            for b in self._moving:
                f = self._frames[b]
                f.position = xpos[b]
                f.wxyz = xquat[b]
        self.pushes += 1

    def _run(self) -> None:
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.push()
            except Exception:  # e.g. viser's thread-unsafe wake-up race: log, keep streaming
                log.exception("scene stream push failed")
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.perf_counter()))
