"""The 3D scene in the browser: meshes sent once, body poses streamed at the control rate.

Runs its own publisher thread that reads the sim's latest snapshot at `rate_hz` and pushes the
poses of moving bodies inside one `server.atomic()` block. Node names: `/world/<body>` with
MuJoCo's `/` in body names replaced by `.` (e.g. `/world/so100.Upper_Arm`).
"""

from __future__ import annotations

import threading
import time

import mujoco
import viser

from app.scene_meshes import BodyMesh, body_meshes, moving_bodies
from app.sim_thread import SimThread


def node_name(body: str) -> str:
    return "/world/" + body.replace("/", ".")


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
        for b in range(1, model.nbody):
            name = model.body(b).name
            self._frames[b] = scene.add_frame(
                node_name(name),
                show_axes=False,
                position=snap.xpos[b],
                wxyz=snap.xquat[b],
            )
        for i, m in enumerate(self.meshes):
            if m.body_id == 0:  # world geoms (zones) are static
                parent = "/world/static"
            else:
                parent = node_name(m.body)
            r, g, b, a = m.rgba
            scene.add_mesh_simple(
                f"{parent}/mesh{i}",
                m.vertices,
                m.faces,
                color=(int(255 * r), int(255 * g), int(255 * b)),
                opacity=a if a < 1.0 else None,
                flat_shading=False,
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
            self.push()
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.perf_counter()))
