"""Datasets on disk under the data directory: list them (read from `meta/` only), roll back an
append a killed writer left half done, move one to the trash (recoverable), and hold or copy
them for a job that reads them (a finetune).

Every function that takes a name checks it with `validate_name`, so a name typed in the browser
never becomes an arbitrary path. `held(roots)` takes the datasets' writer locks (a save waits,
trash refuses) for as long as a reader needs them whole; `copy_dataset` makes the snapshot a
finetune then trains on, so saving into (or trashing) the original later cannot change it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from policy.data.journal import EpisodeJournal, WriterLock
from policy.data.writer import NAME_PATTERN, RESERVED_NAMES, DatasetNameError, validate_name


@dataclass(frozen=True)
class DatasetSummary:
    """What `list_datasets` reads from a dataset's `meta/` folder."""

    name: str
    root: Path
    episodes: int
    frames: int
    tasks: tuple[str, ...]
    fps: int


def recover_dataset(data_dir: str | Path, name: str) -> bool:
    """Roll back an episode append that a killed writer left half done; True if it did.

    Safe to call any time: a dataset being written by a live writer is left alone. Call it
    before reading a dataset from another process (e.g. before a finetune job).
    """
    root = Path(data_dir) / validate_name(name)
    lock = WriterLock(root)
    if not root.exists() or not lock.try_acquire():
        return False
    try:
        return EpisodeJournal(root).recover()
    finally:
        lock.release()


def _tasks(root: Path) -> tuple[str, ...]:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        return ()
    table = pq.read_table(path)
    col = "task" if "task" in table.column_names else "__index_level_0__"
    return tuple(str(t) for t in table.column(col).to_pylist())


def list_datasets(data_dir: str | Path) -> list[DatasetSummary]:
    """Datasets directly under `data_dir`, by name, read from their `meta/` files only."""
    base = Path(data_dir)
    if not base.is_dir():
        return []
    out = []
    for root in sorted(base.iterdir()):
        info_path = root / "meta" / "info.json"
        if NAME_PATTERN.fullmatch(root.name) is None or not info_path.is_file():
            continue
        if root.name.lower() in RESERVED_NAMES:
            continue
        recover_dataset(base, root.name)
        journal = EpisodeJournal(root)
        if journal.is_open:  # a live writer is appending: report the state before it
            info_path = journal.dir / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        out.append(
            DatasetSummary(
                name=root.name,
                root=root,
                episodes=int(info["total_episodes"]),
                frames=int(info["total_frames"]),
                tasks=_tasks(root),
                fps=int(info["fps"]),
            )
        )
    return out


def trash_dataset(data_dir: str | Path, name: str) -> Path:
    """Move dataset `name` to `data_dir/.trash/<name>-<UTC time>` (recoverable by moving it
    back) and return the new path. Refuses an invalid name, a missing dataset, or one a writer
    holds right now (its writer lock)."""
    root = Path(data_dir) / validate_name(name)
    if not (root / "meta" / "info.json").is_file():
        raise DatasetNameError(f"no dataset named {name!r} in {data_dir}")
    lock = WriterLock(root)
    if not lock.try_acquire():
        raise DatasetNameError(
            f"dataset {name!r} is in use (an episode is being saved into it, or a finetune is "
            "copying it); try again in a moment"
        )
    try:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        dest = Path(data_dir) / ".trash" / f"{name}-{stamp}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        n = 1
        while dest.exists():
            n += 1
            dest = dest.with_name(f"{name}-{stamp}-{n}")
        root.rename(dest)
        return dest
    finally:
        lock.release()


@contextlib.contextmanager
def held(roots: Iterable[str | Path]) -> Iterator[None]:
    """Hold the writer locks of the datasets at `roots` for the block: waits for a save in
    progress to finish, rolls back an append a dead writer left half done, and then no episode
    is written into them (saves wait) and `trash_dataset` refuses them until the block ends.
    Locks are taken in path order, so two holders never deadlock."""
    locks: list[WriterLock] = []
    try:
        for root in sorted({Path(r).resolve() for r in roots}):
            lock = WriterLock(root)
            lock.try_acquire(blocking=True)
            locks.append(lock)
            if root.exists():
                EpisodeJournal(root).recover()
        yield
    finally:
        for lock in reversed(locks):
            lock.release()


def copy_dataset(src: str | Path, dest: str | Path) -> Path:
    """Copy the dataset at `src` to the new folder `dest` (hold its lock with `held`); the copy
    is written under `<dest>.partial` and renamed, so `dest` is whole or absent."""
    src, dest = Path(src), Path(dest)
    if dest.exists():
        raise FileExistsError(f"{dest} exists; nothing is overwritten")
    partial = dest.with_name(dest.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(src, partial)
    os.replace(partial, dest)
    return dest


__all__ = [
    "DatasetSummary",
    "copy_dataset",
    "held",
    "list_datasets",
    "recover_dataset",
    "trash_dataset",
]
