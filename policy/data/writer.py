"""Writing and listing this playground's LeRobot v3 datasets, through lerobot's own API.

A dataset lives at `<data_dir>/<name>` with repo_id `local/<name>`, fps `FPS` (30), robot_type
`so100_follower` and the features of `policy.features.dataset_features()`. Joint values are
SO-100 units (5 x [deg], gripper [0..100]); images are uint8 (H, W, 3) RGB; times are [s].

Every saved episode is final: `DatasetWriter` resumes the dataset, writes one episode, finalizes,
and journals the append (`policy.data.journal`), so a writer killed at any moment leaves the
episodes saved before it loadable. The first episode is written to `<data_dir>/.staging-<name>`
and renamed into place, so `<data_dir>/<name>` never exists without an episode.

Calls block for seconds (rendering, AV1 encoding): run them on a worker thread, never on the
thread that paces the 30 Hz control loop.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Final, NamedTuple

import mujoco
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from policy.data.journal import EpisodeJournal, WriterLock
from policy.data.realtime import no_realtime
from policy.features import (
    ACTION,
    CAMERAS,
    FPS,
    IMAGE_SIZE,
    ROBOT_TYPE,
    STATE,
    TASK,
    dataset_features,
    image_key,
)
from scenes.render import CameraRenderer

logger = logging.getLogger(__name__)

NAME_MAX_CHARS: Final = (
    64  # app.limits.DATASET_NAME_MAX_CHARS is the same (policy/ can't import app/)
)
NAME_PATTERN: Final = re.compile(rf"[A-Za-z0-9_-]{{1,{NAME_MAX_CHARS}}}")
#: folders of the data directory that are not datasets (compared in lower case)
RESERVED_NAMES: Final = frozenset({"runs", "replays", ".trash"})
REPO_PREFIX: Final = "local/"


class DatasetNameError(ValueError):
    """A dataset name that is not 1-64 characters of [A-Za-z0-9_-], or a reserved one."""


class EmptyEpisodeError(ValueError):
    """An episode with no frames: nothing was written."""


class Frame(NamedTuple):
    """One recorded control tick."""

    state: np.ndarray  # (6,) float32, SO-100 units
    action: np.ndarray  # (6,) float32, SO-100 units (absolute joint targets)
    images: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8 RGB


class EpisodeTiming(NamedTuple):
    """Where the time of one `write_episode*` call went [s]."""

    episode_index: int
    frames: int
    render_s: float  # rendering camera images (0 when the images were given)
    frames_s: float  # add_frame: validating and staging frames as PNG files
    encode_s: float  # save_episode + finalize: AV1 encoding, parquet, stats, metadata
    total_s: float


def validate_name(name: str) -> str:
    """`name` if it is a valid dataset name, else `DatasetNameError`: 1-64 characters of
    A-Z a-z 0-9 _ -, and not one of the app's own folders (`RESERVED_NAMES`, any case)."""
    if not isinstance(name, str) or NAME_PATTERN.fullmatch(name) is None:
        shown = repr(name) if len(repr(name)) <= 80 else repr(name)[:77] + "..."
        raise DatasetNameError(
            f"invalid dataset name {shown}: use 1-{NAME_MAX_CHARS} characters of A-Z a-z 0-9 "
            "_ - (a name, not a path)"
        )
    if name.lower() in RESERVED_NAMES:
        raise DatasetNameError(
            f"{name!r} is reserved for the app's own folder {name.lower()!r}; "
            f"choose another dataset name (not one of {sorted(RESERVED_NAMES)})"
        )
    return name


def repo_id_for(name: str) -> str:
    """The lerobot repo_id of the local dataset `name`: `local/<name>`."""
    return REPO_PREFIX + validate_name(name)


class DatasetWriter:
    """Appends whole episodes to the dataset `<data_dir>/<name>`, creating it on first write.

    One episode at a time per dataset, across threads and processes: a second save waits for
    the first. Each call opens, writes, finalizes and closes the lerobot dataset, so nothing
    is left open between episodes.
    """

    def __init__(
        self,
        data_dir: str | Path,
        name: str,
        cameras: tuple[str, ...] = CAMERAS,
        image_size: int = IMAGE_SIZE,
        image_writer_threads: int = 0,
        parallel_encoding: bool = False,
    ) -> None:
        """`image_size` [px] square camera frames; `image_writer_threads` > 0 writes staging
        PNGs on threads. `parallel_encoding` encodes the cameras in lerobot's forked process
        pool: off by default, because those workers outlive a killed writer (they hang as
        orphans) and forking a multi-threaded app is unsafe; SVT-AV1 is multi-threaded anyway."""
        self.name = validate_name(name)
        self.repo_id = repo_id_for(name)
        self.data_dir = Path(data_dir)
        self.root = self.data_dir / name
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.features = dataset_features(self.cameras, self.image_size)
        self.image_writer_threads = image_writer_threads
        self.parallel_encoding = parallel_encoding
        self._staging = self.data_dir / f".staging-{name}"
        self._journal = EpisodeJournal(self.root)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        lock = WriterLock(self.root)
        if lock.try_acquire():  # else a live writer is busy with this dataset: leave it be
            try:
                self._recover()
            finally:
                lock.release()
        if self.root.exists():
            self._check_compatible()

    # ---- public --------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Episodes saved so far (0 before the first write)."""
        info = self.root / "meta" / "info.json"
        return int(json.loads(info.read_text())["total_episodes"]) if info.is_file() else 0

    def write_episode(self, frames: Sequence[Frame | tuple], task: str) -> EpisodeTiming:
        """Save one episode of frames `(state (6,), action (6,), images {camera: (H, W, 3)})`."""
        frames = [Frame(*f) for f in frames]
        self._check_task(task)
        for i, f in enumerate(frames):
            self._check_vectors(np.asarray(f.state)[None], np.asarray(f.action)[None], i)
            self._check_images(f.images, i)
        return self._write(iter(frames), len(frames), task, render_s=None)

    def write_episode_from_qpos(
        self,
        qpos: Sequence[np.ndarray] | np.ndarray,
        states: Sequence[np.ndarray] | np.ndarray,
        actions: Sequence[np.ndarray] | np.ndarray,
        task: str,
        model: mujoco.MjModel | None = None,
        renderer: CameraRenderer | None = None,
    ) -> EpisodeTiming:
        """Save one episode recorded as sim states, rendering its images now.

        `qpos` (T, nq) full MuJoCo qpos per tick (e.g. `SimSnapshot.qpos`), `states` and
        `actions` (T, 6) SO-100 units. Give `model` (a renderer of `image_size` is made and
        closed here, on the calling thread) or a `renderer` owned by the calling thread.
        """
        self._check_task(task)
        q = np.asarray(qpos, dtype=np.float64)
        s = np.asarray(states, dtype=np.float32)
        a = np.asarray(actions, dtype=np.float32)
        if len(q) == 0:
            self._refuse_empty()
        if q.ndim != 2 or not (len(q) == len(s) == len(a)):
            raise ValueError(
                f"qpos (T, nq), states (T, 6) and actions (T, 6) must have one row per tick; "
                f"got {q.shape}, {s.shape}, {a.shape}"
            )
        self._check_vectors(s, a, 0)
        if (model is None) == (renderer is None):
            raise ValueError("give exactly one of `model` or `renderer` to render the episode")
        own = renderer is None
        rend = (
            renderer
            if renderer is not None
            else CameraRenderer(model, self.image_size, self.image_size)
        )
        if (rend.width, rend.height) != (self.image_size, self.image_size):
            raise ValueError(
                f"renderer makes {rend.width}x{rend.height} images, the dataset "
                f"{self.name!r} stores {self.image_size}x{self.image_size}"
            )
        if q.shape[1] != rend.model.nq:
            raise ValueError(
                f"qpos has {q.shape[1]} values per tick, the model has nq={rend.model.nq}"
            )
        clock = [0.0]

        def rendered() -> Iterator[Frame]:
            for t in range(len(q)):
                t0 = time.perf_counter()
                images = rend.render(q[t], self.cameras)
                clock[0] += time.perf_counter() - t0
                yield Frame(s[t], a[t], images)

        try:
            return self._write(rendered(), len(q), task, render_s=clock)
        finally:
            if own:
                rend.close()

    # ---- internals -----------------------------------------------------------------------
    def _write(
        self, frames: Iterator[Frame], n: int, task: str, render_s: list[float] | None
    ) -> EpisodeTiming:
        if n == 0:
            self._refuse_empty()
        with WriterLock(self.root):
            t_start = time.perf_counter()
            self._recover()
            first = not self.root.exists()
            if first:
                shutil.rmtree(self._staging, ignore_errors=True)
            else:
                self._journal.begin()
            ds: LeRobotDataset | None = None
            try:
                ds = self._open(first)
                episode_index = ds.meta.total_episodes
                t0 = time.perf_counter()
                for f in frames:
                    frame = {
                        STATE: np.asarray(f.state, np.float32),
                        ACTION: np.asarray(f.action, np.float32),
                        TASK: task,
                    }
                    for cam in self.cameras:
                        frame[image_key(cam)] = f.images[cam]
                    ds.add_frame(frame)
                t1 = time.perf_counter()
                no_realtime()  # SVT-AV1 would turn this thread SCHED_FIFO 99 (realtime.py)
                ds.save_episode(parallel_encoding=self.parallel_encoding)
                ds.finalize()
                t2 = time.perf_counter()
            except BaseException:
                self._abort(ds, first)
                raise
            _remove_empty_staging_images(self._staging if first else self.root)
            if first:
                self._staging.rename(self.root)
            else:
                self._journal.commit()
            rs = render_s[0] if render_s is not None else 0.0
            return EpisodeTiming(
                episode_index=episode_index,
                frames=n,
                render_s=rs,
                frames_s=t1 - t0 - rs,
                encode_s=t2 - t1,
                total_s=time.perf_counter() - t_start,
            )

    def _open(self, first: bool) -> LeRobotDataset:
        """A write-mode lerobot dataset: a new one in the staging dir, or the existing one."""
        if first:
            return LeRobotDataset.create(
                self.repo_id,
                fps=FPS,
                features=self.features,
                root=self._staging,
                robot_type=ROBOT_TYPE,
                use_videos=True,
                image_writer_threads=self.image_writer_threads,
                video_backend="pyav",
            )
        return LeRobotDataset.resume(
            self.repo_id,
            root=self.root,
            video_backend="pyav",
            image_writer_threads=self.image_writer_threads,
        )

    def _abort(self, ds: LeRobotDataset | None, first: bool) -> None:
        """Undo a failed append; the caller re-raises the original error."""
        try:
            if ds is not None:
                ds.finalize()  # closes lerobot's writers so nothing is written after the undo
        except Exception:
            logger.exception("dataset %s: finalize after a failed episode also failed", self.name)
        if first:
            shutil.rmtree(self._staging, ignore_errors=True)
        else:
            self._journal.rollback()

    def _recover(self) -> None:
        if self._staging.exists():
            logger.warning("dataset %s: removing a first episode left unfinished", self.name)
            shutil.rmtree(self._staging)
        if self.root.exists():
            self._journal.recover()

    def _check_compatible(self) -> None:
        info = json.loads((self.root / "meta" / "info.json").read_text())
        if info["fps"] != FPS:
            raise ValueError(f"dataset {self.name!r} has fps {info['fps']}, this writer {FPS}")
        theirs = {k: tuple(v["shape"]) for k, v in info["features"].items()}
        for key, ft in self.features.items():
            if theirs.get(key) != tuple(ft["shape"]):
                raise ValueError(
                    f"dataset {self.name!r} stores {key} as {theirs.get(key)}, this writer "
                    f"writes {tuple(ft['shape'])}: use another dataset name"
                )

    def _refuse_empty(self) -> None:
        raise EmptyEpisodeError(
            f"refusing to save an episode with 0 frames to dataset {self.name!r}: "
            "record at least one control tick"
        )

    @staticmethod
    def _check_task(task: str) -> None:
        if not isinstance(task, str) or not task.strip():
            raise ValueError(f"an episode needs a non-empty task instruction, got {task!r}")

    @staticmethod
    def _check_vectors(states: np.ndarray, actions: np.ndarray, first: int) -> None:
        for label, v in (("state", states), ("action", actions)):
            if v.ndim != 2 or v.shape[1] != 6:
                raise ValueError(
                    f"{label} rows must be (6,) SO-100 values, got {v.shape[1:]} at frame {first}"
                )
            bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
            if len(bad):
                raise ValueError(f"{label} of frame {first + int(bad[0])} is not finite")

    def _check_images(self, images: dict[str, np.ndarray], i: int) -> None:
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"frame {i} lacks images for {missing}; cameras are {self.cameras}")
        want = (self.image_size, self.image_size, 3)
        for cam in self.cameras:
            img = images[cam]
            if img.shape != want or img.dtype != np.uint8:
                raise ValueError(
                    f"frame {i} camera {cam!r}: expected uint8 {want}, got {img.dtype} {img.shape}"
                )


def _remove_empty_staging_images(root: Path) -> None:
    """lerobot leaves empty `images/<key>/` folders behind after encoding; drop them."""
    images = root / "images"
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)


__all__ = [
    "DatasetNameError",
    "DatasetWriter",
    "EmptyEpisodeError",
    "EpisodeTiming",
    "Frame",
    "NAME_MAX_CHARS",
    "RESERVED_NAMES",
    "repo_id_for",
    "validate_name",
]
