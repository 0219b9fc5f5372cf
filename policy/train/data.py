"""The datasets and checkpoints of a finetune: checked before training starts, merged when
there are several, and the run's checkpoints found afterwards.

lerobot 0.6.1 trains on one dataset (`MultiLeRobotDataset` "isn't supported for now" in
`datasets/factory.py`), so several datasets are merged first with lerobot's own
`lerobot.datasets.aggregate.aggregate_datasets` (same fps, robot type and features required).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from policy.data.integrity import missing_parts, remerge_problem
from policy.data.journal import EpisodeJournal
from policy.features import ACTION, IMAGE_PREFIX, STATE
from policy.smolvla.checkpoint import CheckpointError


class FinetuneError(RuntimeError):
    """A finetune that cannot start or did not finish; the message says why."""


class NoEpisodesError(FinetuneError):
    """A finetune asked to train on no episodes (empty or missing datasets)."""


@dataclass(frozen=True)
class DatasetInfo:
    """What a finetune needs to know of one dataset, read from `meta/info.json`."""

    root: Path
    episodes: int
    frames: int
    fps: int
    cameras: tuple[str, ...]  # scene camera names, from `observation.images.<name>`
    longest_episode: int  # [frames] from `meta/episodes/` (`frames` while a save is under way)


def read_dataset(root: str | Path) -> DatasetInfo:
    """`DatasetInfo` of a LeRobot v3 dataset dir; `NoEpisodesError` if it has no episodes."""
    root = Path(root).expanduser()
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise NoEpisodesError(f"no dataset at {root} (no meta/info.json): record some demos first")
    try:
        info = json.loads(info_file.read_text())
    except json.JSONDecodeError as e:
        raise FinetuneError(f"{info_file} is not valid JSON: {e}") from e
    episodes = int(info.get("total_episodes", 0))
    if episodes <= 0 or int(info.get("total_frames", 0)) <= 0:
        raise NoEpisodesError(f"dataset {root} has no episodes: record some demos first")
    feats = info.get("features", {})
    for key in (STATE, ACTION):
        shape = tuple(feats.get(key, {}).get("shape", ()))
        if shape != (6,):
            raise FinetuneError(
                f"dataset {root}: '{key}' has shape {shape or 'none'}, the SO-100 scene uses (6,)"
            )
    cameras = tuple(k[len(IMAGE_PREFIX) :] for k in feats if k.startswith(IMAGE_PREFIX))
    if not cameras:
        raise FinetuneError(f"dataset {root} has no camera images; SmolVLA needs at least one")
    if not EpisodeJournal(root).is_open:  # a save under way (or a rollback due) is not a loss
        missing = missing_parts(root)
        if missing:
            raise FinetuneError(
                f"dataset {root} is incomplete, lerobot cannot load it: {'; '.join(missing)}. "
                "Record it again, or move it to the trash"
            )
    frames = int(info["total_frames"])
    return DatasetInfo(root, episodes, frames, int(info["fps"]), cameras, _longest(root, frames))


def _longest(root: Path, frames: int) -> int:
    """The longest episode's length [frames] from `meta/episodes/`; `frames` (the total)
    when none is listed yet."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    try:
        lengths = [n for f in files for n in pq.read_table(f, columns=["length"])["length"]]
    except Exception as e:  # unreadable metadata: what lerobot would trip on too
        raise FinetuneError(f"dataset {root}: meta/episodes/ unreadable ({e})") from e
    return max((int(n.as_py()) for n in lengths), default=frames)


def check_chunk(infos: list[DatasetInfo], chunk_size: int) -> None:
    """Some episode holds one whole action chunk of `chunk_size` steps, or `FinetuneError`:
    lerobot pads a chunk past an episode's end and masks the padding out of the loss, so with
    no episode that long the chunk's tail is never trained, yet the robot executes it."""
    longest = max(infos, key=lambda d: d.longest_episode)
    if longest.longest_episode < chunk_size:
        n, fps = longest.longest_episode, longest.fps
        raise FinetuneError(
            f"too few frames for one action chunk: the longest episode ({longest.root.name}) "
            f"has {n} frames ({n / fps:.1f} s at {fps} Hz), the policy predicts chunks of "
            f"{chunk_size} actions ({chunk_size / fps:.1f} s), so the end of every chunk would "
            f"never be trained; record demos of at least {chunk_size / fps:.1f} s"
        )


def check_datasets(roots: list[str | Path] | tuple[str | Path, ...]) -> list[DatasetInfo]:
    """All datasets read and compatible (same fps and cameras), or an error naming which."""
    if not roots:
        raise NoEpisodesError("no dataset given: pick at least one dataset with episodes")
    infos = [read_dataset(r) for r in roots]
    first = infos[0]
    for d in infos[1:]:
        if (d.fps, d.cameras) != (first.fps, first.cameras):
            raise FinetuneError(
                f"datasets differ: {first.root} has fps {first.fps}, cameras {first.cameras}; "
                f"{d.root} has fps {d.fps}, cameras {d.cameras}"
            )
    if len({d.root.resolve() for d in infos}) != len(infos):
        raise FinetuneError("the same dataset is listed twice")
    if len(infos) > 1:  # they will be merged
        for d in infos:
            if problem := remerge_problem(d.root):
                raise FinetuneError(problem)
    return infos


def merge_datasets(infos: list[DatasetInfo], out_root: Path) -> Path:
    """One dataset at `out_root` holding every episode of `infos` (lerobot's aggregate)."""
    from lerobot.datasets.aggregate import aggregate_datasets

    if out_root.exists():
        raise FinetuneError(f"{out_root} exists; choose another --out (nothing is overwritten)")
    aggregate_datasets(
        repo_ids=[f"local/{d.root.name}" for d in infos],
        aggr_repo_id=f"local/{out_root.name}",
        roots=[d.root for d in infos],
        aggr_root=out_root,
    )
    merged = read_dataset(out_root)
    expected = sum(d.episodes for d in infos)
    if merged.episodes != expected:
        raise FinetuneError(f"merged {merged.episodes} episodes into {out_root}, not {expected}")
    return out_root


def complete_checkpoints(run_dir: Path) -> list[Path]:
    """`pretrained_model` dirs of the run whose save finished, oldest step first."""
    out = []
    for step_dir in (run_dir / "checkpoints").glob("*"):
        if step_dir.is_symlink() or not step_dir.name.isdigit():
            continue
        pm = step_dir / "pretrained_model"
        files = ("config.json", "model.safetensors", "policy_postprocessor.json")
        if all((pm / f).is_file() for f in files) and (step_dir / "training_state").is_dir():
            out.append(pm)
    return sorted(out, key=lambda p: int(p.parent.name))


def repair_last_link(run_dir: Path) -> Path | None:
    """Point `checkpoints/last` at the newest complete checkpoint (a kill between lerobot's
    unlink and symlink leaves none); returns that `pretrained_model` dir or None."""
    done = complete_checkpoints(run_dir)
    if not done:
        return None
    last = run_dir / "checkpoints" / "last"
    target = done[-1].parent
    if not (last / "pretrained_model" / "model.safetensors").is_file():
        if last.is_symlink():
            last.unlink()
        elif last.exists():
            raise CheckpointError(f"{last} exists and is not a symlink; not touching it")
        os.symlink(target.name, last)
    return last / "pretrained_model"


__all__ = [
    "DatasetInfo",
    "FinetuneError",
    "NoEpisodesError",
    "check_chunk",
    "check_datasets",
    "complete_checkpoints",
    "merge_datasets",
    "read_dataset",
    "repair_last_link",
]
