"""Datasets on disk under the data directory: list them (read from `meta/` only), roll back an
append a killed writer left half done, and move one to the trash (recoverable).

Every function takes the data directory and a dataset name checked by `validate_name`, so a
name typed in the browser never becomes an arbitrary path.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from policy.data.journal import EpisodeJournal, WriterLock
from policy.data.writer import NAME_PATTERN, DatasetNameError, validate_name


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
        raise DatasetNameError(f"dataset {name!r} is being written; try again after the save")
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


__all__ = ["DatasetSummary", "list_datasets", "recover_dataset", "trash_dataset"]
