"""Replaying a recorded episode: a see-through ghost in the live scene (review before saving),
and a self-contained HTML page made with viser's scene serializer (share).

Both compute body poses from the recorded `qpos` by forward kinematics on their own `MjData`;
the sim's physics is never touched. Positions [m], quaternions wxyz, times [s].
"""

from __future__ import annotations

import html
import logging
import threading
from pathlib import Path

import mujoco
import numpy as np
import viser

from app.ui import web_assets
from app.ui.framing import frame_workspace
from app.ui.meshes import BodyMesh, moving_bodies
from app.ui.scene_stream import add_bodies
from policy.features import FPS

log = logging.getLogger(__name__)

GHOST_ROOT = "/review"


def episode_poses(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body positions (T, nbody, 3) [m] and orientations (T, nbody, 4) wxyz for `qpos` (T, nq)."""
    data = mujoco.MjData(model)
    T = len(qpos)
    xpos = np.empty((T, model.nbody, 3))
    xquat = np.empty((T, model.nbody, 4))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        xpos[t], xquat[t] = data.xpos, data.xquat
    return xpos, xquat


class GhostReplay:
    """Plays an episode as a translucent copy of the moving bodies in the live scene."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, meshes: list[BodyMesh]):
        self.server, self.model, self.meshes = server, model, meshes
        self._frames: dict[int, viser.FrameHandle] | None = None
        self._root: viser.FrameHandle | None = None
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.playing = False

    def play(self, qpos: np.ndarray, speed: float = 1.0) -> None:
        """Replay `qpos` (T, nq) at `speed` x real time on a thread; stops a replay running."""
        self.stop()
        xpos, xquat = episode_poses(self.model, qpos)
        if self._frames is None:
            self._root = self.server.scene.add_frame(GHOST_ROOT, show_axes=False)
            self._frames = add_bodies(
                self.server.scene,
                self.model,
                self.meshes,
                GHOST_ROOT,
                (xpos[0], xquat[0]),
                moving_bodies(self.model),
                opacity=0.45,
            )
        self._cancel = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(xpos, xquat, speed, self._cancel), daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._cancel.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._root is not None:
            self._root.visible = False

    def _run(self, xpos: np.ndarray, xquat: np.ndarray, speed: float, cancel: threading.Event):
        assert self._frames is not None and self._root is not None
        self.playing = True
        self._root.visible = True
        try:
            for t in range(len(xpos)):
                if cancel.wait(1.0 / (FPS * speed)):
                    return
                with self.server.atomic():
                    for b, f in self._frames.items():
                        f.position, f.wxyz = xpos[t, b], xquat[t, b]
            cancel.wait(1.0)  # hold the last pose a moment
        except Exception:
            log.exception("review replay failed")
        finally:
            self.playing = False
            self._root.visible = False


def export_html(
    model: mujoco.MjModel,
    meshes: list[BodyMesh],
    qpos: np.ndarray,
    path: Path,
    title: str,
    task: str,
    fps: float = 15.0,
) -> Path:
    """Write a self-contained HTML replay of `qpos` (T, nq) to `path`, sampled at `fps` [Hz].

    Builds the scene in a private, loopback-only viser server (so the live scene and other
    browsers are never recorded), serializes it with `get_scene_serializer().as_html()`, and
    adds the banner of `web/replay_banner.html`. Blocks for a few seconds: use a worker thread.
    """
    step = max(1, round(FPS / fps))
    q = np.asarray(qpos)[::step]
    if len(q) == 0:
        raise ValueError("cannot export an episode with 0 frames")
    xpos, xquat = episode_poses(model, q)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        frame_workspace(server.initial_camera)  # recorded: the page opens on the workspace
        server.scene.set_up_direction("+z")
        server.scene.add_grid("/floor", width=2.0, height=2.0, position=(0.0, 0.0, -0.75))
        bodies = list(range(1, model.nbody))
        frames = add_bodies(
            server.scene, model, meshes, "", (xpos[0], xquat[0]), bodies, opacity=None
        )
        moving = moving_bodies(model)
        serializer = server.get_scene_serializer()
        for t in range(len(q)):
            with server.atomic():
                for b in moving:
                    frames[b].position, frames[b].wxyz = xpos[t, b], xquat[t, b]
            serializer.insert_sleep(step / FPS)
        page = serializer.as_html()
    finally:
        server.stop()
    banner = web_assets.read_text("replay_banner.html").format(
        title=html.escape(title),
        task=html.escape(task),
        seconds=f"{len(qpos) / FPS:.1f}",
        frames=len(qpos),
    )
    body = page.index("<body")
    insert_at = page.index(">", body) + 1
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page[:insert_at] + banner + page[insert_at:], encoding="utf-8")
    return path
