"""Is a LeRobot v3 dataset on disk whole? `missing_parts(root)` lists what lerobot would not
find locally, read from `meta/` and the data files' `episode_index` column only.

A dataset lerobot cannot load in full from its root is not refused by lerobot: it falls back
to downloading `local/<name>` from the Hugging Face hub, and the user sees a network or
"offline mode" error that says nothing of the real cause (e.g. a recording killed mid-save
that nothing rolled back, or files deleted by hand). Checking first turns that into one line
that names the missing part.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def _read(files: list[Path], columns: list[str]) -> pa.Table:
    return pa.concat_tables([pq.read_table(f, columns=columns) for f in files])


def _ranges(indices: set[int], n: int) -> str:
    """A short description of which of 0..n-1 are absent from `indices`."""
    absent = sorted(set(range(n)) - indices)
    shown = ", ".join(map(str, absent[:5])) + (" ..." if len(absent) > 5 else "")
    return f"episode(s) {shown} of {n}"


def missing_parts(root: str | Path) -> list[str]:
    """What the dataset at `root` lacks for lerobot to load all its episodes locally, one line
    each ([] when whole). Reads `meta/info.json`, `meta/episodes/` and the data files'
    `episode_index` column; video files are checked for existence only."""
    root = Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        return ["meta/info.json"]
    info = json.loads(info_file.read_text())
    n = int(info.get("total_episodes", 0))
    episode_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not episode_files:
        return ["meta/episodes/ (no episode metadata)"]
    video_keys = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    columns = ["episode_index", "data/chunk_index", "data/file_index"]
    for key in video_keys:
        columns += [f"videos/{key}/chunk_index", f"videos/{key}/file_index"]
    try:
        meta = _read(episode_files, columns).to_pydict()
    except (pa.ArrowInvalid, KeyError, OSError) as e:
        return [f"meta/episodes/ unreadable ({type(e).__name__}: {e})"]
    problems: list[str] = []
    listed = set(meta["episode_index"])
    if listed != set(range(n)):
        problems.append(f"meta/episodes/ lacks {_ranges(listed, n)} (info.json counts {n})")
    wanted: set[str] = set()
    for i in range(len(meta["episode_index"])):
        c, f = meta["data/chunk_index"][i], meta["data/file_index"][i]
        wanted.add(info["data_path"].format(chunk_index=c, file_index=f))
        for key in video_keys:
            c, f = meta[f"videos/{key}/chunk_index"][i], meta[f"videos/{key}/file_index"][i]
            wanted.add(info["video_path"].format(video_key=key, chunk_index=c, file_index=f))
    absent = sorted(p for p in wanted if not (root / p).is_file())
    problems += absent[:5] + ([f"... and {len(absent) - 5} more files"] if len(absent) > 5 else [])
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if data_files and not absent:
        recorded = set(_read(data_files, ["episode_index"]).column(0).to_pylist())
        if recorded != set(range(n)):
            problems.append(f"the data files lack {_ranges(recorded, n)}")
    return problems


def remerge_problem(root: str | Path) -> str | None:
    """Why lerobot 0.6.1's `aggregate_datasets` cannot merge the dataset at `root` again, or
    None. A dataset that merge wrote (a finetune's `RUN.dataset`) lists its episodes' metadata
    as in `meta/episodes/` files that were never written (`meta/episodes/file_index` counts
    one file per source dataset while they were all written into one); lerobot loads it
    (it reads every file there) but a second merge opens the listed files and fails
    (lerobot PR #2861, after 0.6.1)."""
    root = Path(root)
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    columns = ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    try:
        meta = _read(files, columns).to_pydict()
    except (pa.ArrowInvalid, KeyError, OSError, ValueError):
        return None  # older layouts carry no such columns; missing_parts reports damage
    listed = {
        f"meta/episodes/chunk-{c:03d}/file-{f:03d}.parquet"
        for c, f in zip(*meta.values(), strict=True)
    }
    absent = sorted(p for p in listed if not (root / p).is_file())
    if not absent:
        return None
    return (
        f"{root} lists episode metadata in {len(absent)} file(s) it does not have "
        f"({absent[0]}, ...): it was written by a merge (lerobot 0.6.1's aggregate), which "
        "cannot merge it again. Train on it alone, or on the datasets it was merged from"
    )


__all__ = ["missing_parts", "remerge_problem"]
