"""Crash safety for appending an episode to a LeRobot v3 dataset: a small undo journal.

Why it is needed (lerobot 0.6.1, read from `datasets/dataset_writer.py` and
`dataset_metadata.py`): `save_episode()` bumps `meta/info.json` and `meta/stats.json` at once,
but the frame rows go through a `pyarrow.ParquetWriter` that gets its footer only on
`finalize()`, and the episode rows of `meta/episodes/` are buffered (10 by default) until then.
A process killed in between leaves an `info.json` that counts episodes whose parquet files are
unreadable: the whole dataset fails to load, earlier episodes included.

How it is avoided: `policy.data.writer.DatasetWriter` opens the dataset with `LeRobotDataset.resume`
for every episode and calls `finalize()` after it. A resumed writer never appends to an
existing file: it starts the next `data/`, `videos/<key>/` and `meta/episodes/` file. So the
only files that one saved episode changes in place are the three in `JOURNALED_META`. Before the
episode is written, `EpisodeJournal.begin` lists every file of the dataset and copies those
three aside; `commit` drops the journal; `rollback` (run by `recover` when a journal is found,
i.e. the writer died) restores the three files and deletes every file that the listing lacks.

A writer holds `WriterLock` (released by the kernel when the process dies) while it writes;
`recover` only rolls back when it can take that lock, so a live writer in another thread or
process is never undone.

The journal lives beside the dataset (`<data_dir>/.journal-<name>`), never inside it. It is
created under a temporary name and renamed into place, so a journal is either complete or
absent. Atomic renames survive SIGKILL; no fsync is done, so power loss is not covered.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import threading
from pathlib import Path
from types import TracebackType
from typing import Final, Self

logger = logging.getLogger(__name__)

#: Dataset files that lerobot rewrites in place when an episode is saved.
JOURNALED_META: Final = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
_MANIFEST: Final = "manifest.json"


def _list_files(root: Path) -> list[str]:
    """Every file under `root`, as sorted POSIX paths relative to it."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if not p.is_dir())


_IN_PROCESS: dict[Path, threading.Lock] = {}
_IN_PROCESS_GUARD = threading.Lock()


class WriterLock:
    """Exclusive lock of one dataset, across threads and across processes.

    Across processes it is a POSIX record lock (`lockf`) on `<data_dir>/.lock-<name>`: the
    kernel drops it when the owning process dies, and, unlike `flock`, forked children (such as
    lerobot's encoder pool) do not inherit it, so orphans of a killed writer cannot keep it.
    POSIX locks do not exclude threads of one process, hence the per-path `threading.Lock`.
    """

    def __init__(self, root: Path) -> None:
        self.path = (Path(root).parent / f".lock-{Path(root).name}").resolve()
        with _IN_PROCESS_GUARD:
            self._thread_lock = _IN_PROCESS.setdefault(self.path, threading.Lock())
        self._fd: int | None = None

    def try_acquire(self, blocking: bool = False) -> bool:
        """Take the lock; with `blocking`, wait for the writer that holds it to finish."""
        if not self._thread_lock.acquire(blocking=blocking):
            return False
        fd = os.open(self.path, os.O_CREAT | os.O_RDWR | os.O_CLOEXEC, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX if blocking else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            self._thread_lock.release()
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.lockf(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
            self._thread_lock.release()

    def __enter__(self) -> Self:
        """Waits for any other writer of this dataset (`try_acquire` does not wait)."""
        self.try_acquire(blocking=True)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


class EpisodeJournal:
    """Undo journal for one episode append to the dataset at `root`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        base = self.root.parent
        self.dir = base / f".journal-{self.root.name}"  # complete journal: an append is open
        self._tmp = base / f".journal-{self.root.name}.tmp"  # being written
        self._done = base / f".journal-{self.root.name}.done"  # being deleted

    @property
    def is_open(self) -> bool:
        return self.dir.is_dir()

    def begin(self) -> None:
        """Record the dataset's files and back up `JOURNALED_META`; call before writing."""
        if self.is_open:
            raise RuntimeError(f"an append to {self.root} is already journaled at {self.dir}")
        shutil.rmtree(self._tmp, ignore_errors=True)
        (self._tmp / "meta").mkdir(parents=True)
        for rel in JOURNALED_META:
            src = self.root / rel
            if src.is_file():
                shutil.copy2(src, self._tmp / rel)
        (self._tmp / _MANIFEST).write_text(json.dumps(_list_files(self.root)))
        os.replace(self._tmp, self.dir)

    def commit(self) -> None:
        """The episode is saved and finalized: forget the undo information."""
        os.replace(self.dir, self._done)
        shutil.rmtree(self._done)

    def rollback(self) -> list[str]:
        """Restore the dataset to its state at `begin`; returns the removed files (relative)."""
        keep = set(json.loads((self.dir / _MANIFEST).read_text()))
        for rel in JOURNALED_META:
            backup = self.dir / rel
            if backup.is_file():
                tmp = self.root / (rel + ".restore")
                shutil.copy2(backup, tmp)
                os.replace(tmp, self.root / rel)
        removed = [rel for rel in _list_files(self.root) if rel not in keep]
        for rel in removed:
            (self.root / rel).unlink()
        # Empty folders that the failed append created (temp encode dirs, images/, new chunks).
        for d in sorted((p for p in self.root.rglob("*") if p.is_dir()), reverse=True):
            if not any(d.iterdir()):
                d.rmdir()
        self.commit()
        return removed

    def recover(self) -> bool:
        """Undo an append that a dead writer left open. True if something was rolled back.

        The caller must hold the dataset's `WriterLock` (so no live writer owns the journal).
        """
        shutil.rmtree(self._tmp, ignore_errors=True)
        shutil.rmtree(self._done, ignore_errors=True)
        if not self.is_open:
            return False
        removed = self.rollback()
        logger.warning(
            "dataset %s: rolled back an episode that was being saved when its writer died "
            "(%d partial files removed)",
            self.root,
            len(removed),
        )
        return True
