"""`Recorder`: demonstrations recorded on the control tick, saved as LeRobot episodes later.

While recording, a snapshot listener on the sim thread keeps, per control tick, the full `qpos`
the tick started from, the measured joints there (`observation.state`) and the target commanded
during the tick (`action`), all SO-100 units (5 x [deg], gripper [0..100]). Nothing is rendered
on the sim thread: `save` renders the camera frames from the recorded `qpos` on a worker thread
and writes the episode with `policy.data.writer.DatasetWriter`. One episode is held at a time:
record -> stop (review) -> save or discard.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from app.runtime.sim_thread import SimThread
from policy.data.writer import (
    DatasetWriter,
    EmptyEpisodeError,
    EpisodeTiming,
    validate_name,
)
from policy.features import FPS, IMAGE_SIZE
from scenes.env import SimSnapshot
from scenes.render import CameraRenderer

log = logging.getLogger(__name__)

State = Literal["idle", "recording", "stopped", "saving"]
MAX_SECONDS = 600.0  # [s] an episode stops growing after this (memory bound)
RENDER_SHARE = 0.8  # of a save's progress bar: rendering the frames (then encoding the video)


class RecorderError(RuntimeError):
    """A recorder action that is impossible now; the message says what to do instead."""


@dataclass(frozen=True)
class Episode:
    """One recorded demonstration, one row per control tick."""

    qpos: np.ndarray  # (T, nq) full MuJoCo qpos at the start of each tick
    states: np.ndarray  # (T, 6) measured joints, SO-100 units
    actions: np.ndarray  # (T, 6) commanded targets, SO-100 units
    task: str

    @property
    def frames(self) -> int:
        return len(self.qpos)

    @property
    def duration_s(self) -> float:
        return self.frames / FPS  # [s]


@dataclass
class SaveJob:
    """A save running on a worker thread; `progress` in [0, 1]; `error` set if it failed."""

    dataset: str
    frames: int
    progress: float = 0.0
    stage: str = "rendering"
    timing: EpisodeTiming | None = None
    error: BaseException | None = None
    done: threading.Event = field(default_factory=threading.Event)
    started_s: float = field(default_factory=time.monotonic)  # [s] monotonic clock

    def eta_s(self) -> float | None:
        """Seconds left [s], extrapolated from the progress so far; None before any."""
        if self.done.is_set():
            return 0.0
        if self.progress <= 0.0:
            return None
        elapsed = time.monotonic() - self.started_s
        return elapsed * (1.0 - self.progress) / self.progress

    def describe(self) -> str:
        """One line for the UI, e.g. "rendering 45 / 90 frames, about 12 s left"."""
        if self.done.is_set():
            return self.stage
        eta = self.eta_s()
        left = f", about {eta:.0f} s left" if eta is not None else ""
        if self.stage == "rendering":
            done = round(self.progress / RENDER_SHARE * self.frames)
            return f"rendering {done} / {self.frames} frames{left}"
        return f"{self.stage} the video{left}"

    def wait(self, timeout: float | None = None) -> EpisodeTiming:
        """Block until saved; re-raises the worker's error."""
        if not self.done.wait(timeout):
            raise TimeoutError(f"saving to {self.dataset!r} did not finish in {timeout} s")
        if self.error is not None:
            raise self.error
        assert self.timing is not None
        return self.timing


class _ProgressRenderer(CameraRenderer):
    """A `CameraRenderer` that reports how many frames it has rendered to a `SaveJob`."""

    def __init__(self, model: mujoco.MjModel, size: int, job: SaveJob, share: float) -> None:
        super().__init__(model, size, size)
        self._job, self._share, self._count = job, share, 0

    def render(self, qpos: np.ndarray, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
        out = super().render(qpos, cameras)
        self._count += 1
        self._job.progress = self._share * self._count / max(1, self._job.frames)
        if self._count == self._job.frames:
            self._job.stage = "encoding"
        return out


class Recorder:
    """Start / stop / save / discard one episode at a time (thread-safe)."""

    def __init__(self, sim: SimThread, data_dir: str | Path, image_size: int = IMAGE_SIZE) -> None:
        self.sim = sim
        self.model = sim.env.model
        self.data_dir = Path(data_dir)
        self.image_size = image_size
        self.max_frames = int(MAX_SECONDS * FPS)
        self._lock = threading.Lock()
        self._state: State = "idle"
        self._task = ""
        self._qpos: list[np.ndarray] = []
        self._states: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._prev: SimSnapshot | None = None
        self.truncated = False  # the episode hit `max_frames`
        self.interrupted = ""  # why recording stopped by itself (e.g. a reset), else ""
        self.episode: Episode | None = None  # the stopped (or last saved) episode
        self.last_saved: tuple[str, int] | None = None  # (dataset, episode index)
        self.job: SaveJob | None = None
        sim.add_snapshot_listener(self._on_snapshot)

    # ---- state --------------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._state

    @property
    def task(self) -> str:
        """The task of the episode being recorded (or the last one)."""
        return self._task

    @property
    def frames(self) -> int:
        """Frames recorded so far (or in the stopped episode)."""
        with self._lock:
            if self._state == "recording":
                return len(self._qpos)
            return self.episode.frames if self.episode is not None else 0

    # ---- actions (any thread) -------------------------------------------------------------------
    def start(self, task: str) -> None:
        """Start a new episode for the instruction `task` (the unsaved one, if any, is dropped)."""
        task = " ".join(str(task).split())
        if not task:
            raise RecorderError("Type the task first (what the demonstration does), then Start.")
        with self._lock:
            if self._state in ("recording", "saving"):
                raise RecorderError(f"already {self._state}: wait, or Stop first")
            self._task, self._prev = task, None
            self._qpos, self._states, self._actions = [], [], []
            self.truncated, self.interrupted = False, ""
            self.episode = None
            self._state = "recording"

    def stop(self) -> Episode:
        """Stop recording; the episode is kept for review until saved or discarded."""
        with self._lock:
            if self._state != "recording":
                raise RecorderError("not recording: press Start first")
            self._finish_locked()
            assert self.episode is not None
            return self.episode

    def discard(self) -> None:
        """Drop the unsaved episode (a recording in progress is stopped first)."""
        with self._lock:
            if self._state == "saving":
                raise RecorderError("saving is in progress; it cannot be discarded now")
            self._state, self.episode = "idle", None
            self._qpos, self._states, self._actions = [], [], []

    def save(self, dataset: str) -> SaveJob:
        """Render and write the stopped episode into `<data_dir>/<dataset>` on a worker thread."""
        validate_name(dataset)  # DatasetNameError with the rule
        with self._lock:
            if self._state == "recording":
                raise RecorderError("still recording: press Stop, then Save")
            if self._state == "saving":
                raise RecorderError("a save is already running")
            ep = self.episode
            if ep is None:
                raise RecorderError("nothing to save: record an episode first (Start, Stop)")
            if ep.frames == 0:
                raise EmptyEpisodeError(
                    "the episode has 0 frames (was the sim paused?): record at least one tick"
                )
            self._state = "saving"
            job = self.job = SaveJob(dataset=dataset, frames=ep.frames)
        worker = threading.Thread(target=self._save, args=(ep, job), name="save", daemon=True)
        worker.start()
        return job

    # ---- workers ---------------------------------------------------------------------------------
    def _save(self, ep: Episode, job: SaveJob) -> None:
        renderer: CameraRenderer | None = None
        try:
            writer = DatasetWriter(self.data_dir, job.dataset, image_size=self.image_size)
            renderer = _ProgressRenderer(self.model, self.image_size, job, share=RENDER_SHARE)
            timing = writer.write_episode_from_qpos(
                ep.qpos, ep.states, ep.actions, ep.task, renderer=renderer
            )
            job.timing, job.progress, job.stage = timing, 1.0, "saved"
            with self._lock:
                self.last_saved = (job.dataset, timing.episode_index)
                self._state = "idle"
            log.info("saved episode %d to %s (%s)", timing.episode_index, job.dataset, timing)
        except BaseException as e:  # reported through the job; the episode stays for a retry
            log.exception("saving the episode to %s failed", job.dataset)
            job.error, job.stage = e, "failed"
            with self._lock:
                self._state = "stopped"
        finally:
            if renderer is not None:
                renderer.close()
            job.done.set()

    def _on_snapshot(self, snap: SimSnapshot) -> None:
        """Sim thread, every tick: O(1) list appends of arrays the snapshot already copied."""
        if self._state != "recording":
            return
        with self._lock:
            if self._state != "recording":
                return
            prev = self._prev
            self._prev = snap
            if prev is None:
                return
            if snap.tick != prev.tick + 1:  # a reset (or a new seed) broke the episode
                self.interrupted = "the scene was reset; recording stopped"
                self._finish_locked()
                return
            if len(self._qpos) >= self.max_frames:
                self.truncated = True
                return
            self._qpos.append(prev.qpos)  # the state this tick started from
            self._states.append(prev.joints)
            self._actions.append(snap.target)  # the command applied during this tick

    def _finish_locked(self) -> None:
        nq = self.model.nq
        self.episode = Episode(
            qpos=np.array(self._qpos).reshape(-1, nq),
            states=np.array(self._states, dtype=np.float32).reshape(-1, 6),
            actions=np.array(self._actions, dtype=np.float32).reshape(-1, 6),
            task=self._task,
        )
        self._state = "stopped"
