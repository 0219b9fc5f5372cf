"""Open-loop check of a policy on recorded frames: the first thing to look at when a trained
policy fails in the sim (units, camera mapping, normalisation, an off-by-one between state and
action).

`open_loop(policy, dataset_dir)` feeds recorded frames (every `stride`-th of the chosen episodes)
to `policy.infer` exactly as the sim would (`Observation`: state in SO-100 units, camera images
(H, W, 3) uint8, the episode's task) and compares action `horizon` of each chunk with the action
recorded `horizon` frames later in the same episode (30 Hz frames; frames without that many
after them are skipped). At horizon 0 a policy that merely continues the current state looks
good; a chunk that knows where the cube is stays right 15-30 steps ahead. Errors are
normalised per joint by the dataset's action std, so 0 is a perfect match, and about 1 is no
better than always predicting the mean; `plot(result, path)` draws predicted against recorded
per joint (PNG).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policy.data.integrity import missing_parts
from policy.features import ACTION, FEATURE_NAMES, IMAGE_PREFIX, STATE
from policy.types import Observation, Policy


class DiagnoseError(ValueError):
    """The dataset cannot be fed to this policy; the message says why."""


@dataclass(frozen=True)
class OpenLoop:
    """Predicted against recorded actions at N recorded frames (SO-100 units)."""

    dataset: str
    policy: str
    episode: np.ndarray  # (N,) episode index of each frame
    frame: np.ndarray  # (N,) frame index within its episode
    predicted: np.ndarray  # (N, 6) action `horizon` of the chunk predicted at that frame
    recorded: np.ndarray  # (N, 6) the action the demonstration took `horizon` frames later
    scale: np.ndarray  # (6,) the dataset's action std per joint (floor 1e-3)
    horizon: int = 0  # [frames] how far into each chunk the comparison looks

    @property
    def joint_error(self) -> np.ndarray:
        """(6,) RMSE / std per joint (0 = perfect, ~1 = predicting the mean)."""
        rmse = np.sqrt(np.mean((self.predicted - self.recorded) ** 2, axis=0))
        return rmse / self.scale

    @property
    def error(self) -> float:
        """The mean of `joint_error`: one number to compare checkpoints by."""
        return float(np.mean(self.joint_error))

    def summary(self) -> dict[str, object]:
        return {
            "dataset": self.dataset,
            "policy": self.policy,
            "frames": int(len(self.frame)),
            "horizon": self.horizon,
            "normalised_error": self.error,
            "joint_error": dict(zip(FEATURE_NAMES, map(float, self.joint_error), strict=True)),
        }


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float in [0, 1] -> uint8."""
    return (np.clip(image, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def _camera_names(features: dict[str, dict]) -> tuple[str, ...]:
    return tuple(k[len(IMAGE_PREFIX) :] for k in features if k.startswith(IMAGE_PREFIX))


def _check(policy: Policy, features: dict[str, dict], root: Path) -> tuple[str, ...]:
    """The dataset's cameras, after checking it holds what `policy` reads."""
    for key in (STATE, ACTION):
        shape = tuple(features.get(key, {}).get("shape", ()))
        if shape != (6,):
            raise DiagnoseError(f"{root}: '{key}' must be a (6,) SO-100 feature, found {shape}")
    cameras = _camera_names(features)
    missing = [c for c in policy.cameras if c not in cameras]
    if missing:
        raise DiagnoseError(
            f"{root} has no camera {missing} for {policy.name} (it has {list(cameras)}); "
            "record with the cameras the policy was trained on"
        )
    return cameras


def open_loop(
    policy: Policy,
    dataset_dir: str | Path,
    *,
    episodes: Sequence[int] | None = None,
    stride: int = 5,
    max_frames: int = 300,
    horizon: int = 0,
    on_frame: Callable[[int, int], None] | None = None,
) -> OpenLoop:
    """Run `policy` on every `stride`-th frame of `episodes` (default all) of the LeRobot
    dataset at `dataset_dir`, at most `max_frames` frames, comparing action `horizon` of each
    chunk with the action recorded `horizon` frames later. `on_frame(done, total)` reports
    progress. `DiagnoseError` when the dataset cannot be read or does not fit the policy."""
    if stride < 1 or max_frames < 1:
        raise DiagnoseError(f"stride and max_frames must be >= 1, got {stride}, {max_frames}")
    if horizon < 0:
        raise DiagnoseError(f"horizon must be >= 0 frames, got {horizon}")
    root = Path(dataset_dir)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DiagnoseError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    cameras = _check(policy, info.get("features", {}), root)

    missing = missing_parts(root)
    if missing:
        raise DiagnoseError(f"{root} is incomplete, lerobot cannot load it: {'; '.join(missing)}")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    except Exception as e:  # a half-written or foreign dataset: say which and why
        raise DiagnoseError(f"{root} cannot be loaded by lerobot: {type(e).__name__}: {e}") from e
    stats = ds.meta.stats.get(ACTION, {})
    scale = np.maximum(np.asarray(stats.get("std", np.ones(6)), np.float64).reshape(6), 1e-3)
    ep_index = np.asarray(ds.hf_dataset["episode_index"])
    frame_index = np.asarray(ds.hf_dataset["frame_index"])
    wanted = np.arange(len(ds))
    if episodes is not None:
        unknown = sorted(set(episodes) - set(ep_index.tolist()))
        if unknown:
            raise DiagnoseError(
                f"{root} has no episode {unknown} (it has {ds.meta.total_episodes})"
            )
        wanted = wanted[np.isin(ep_index, list(episodes))]
    later = wanted + horizon  # the frame whose recorded action chunk step `horizon` predicts
    same = later < len(ds)
    same[same] = ep_index[later[same]] == ep_index[wanted[same]]
    wanted = wanted[same & (frame_index[wanted] % stride == 0)][:max_frames]
    if len(wanted) == 0:
        raise DiagnoseError(f"{root}: no frames to check (episodes shorter than {horizon}?)")

    predicted, recorded = [], []
    policy.reset()
    for n, i in enumerate(wanted):
        item = ds[int(i)]
        images = {
            cam: (item[IMAGE_PREFIX + cam].permute(1, 2, 0).numpy() * 255.0)
            .round()
            .astype(np.uint8)
            for cam in cameras
            if cam in policy.cameras
        }  # camera -> (H, W, 3) uint8, as the sim renders it
        obs = Observation(
            timestep=int(frame_index[i]),
            state=item[STATE].numpy().astype(np.float64),
            task=str(item["task"]),
            images=images,
        )
        chunk = policy.infer(obs).actions  # (T, 6)
        if horizon >= len(chunk):
            raise DiagnoseError(
                f"horizon {horizon} is beyond {policy.name}'s chunk of {len(chunk)} actions"
            )
        predicted.append(chunk[horizon])
        target = item if horizon == 0 else ds[int(i) + horizon]
        recorded.append(target[ACTION].numpy().astype(np.float64))
        if on_frame is not None:
            on_frame(n + 1, len(wanted))
    return OpenLoop(
        dataset=str(root),
        policy=policy.name,
        episode=ep_index[wanted],
        frame=frame_index[wanted],
        predicted=np.asarray(predicted),
        recorded=np.asarray(recorded),
        scale=scale,
        horizon=horizon,
    )


def plot(result: OpenLoop, path: str | Path) -> Path:
    """Predicted (orange) against recorded (black) actions per joint, one panel each (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    x = np.arange(len(result.frame))
    for j, ax in enumerate(axes.flat):
        ax.plot(x, result.recorded[:, j], color="black", lw=1.5, label="recorded")
        ax.plot(x, result.predicted[:, j], color="#e8641a", lw=1.2, label="predicted")
        unit = "[0..100]" if j == 5 else "[deg]"
        ax.set_title(f"{FEATURE_NAMES[j]} {unit}: error {result.joint_error[j]:.2f}", fontsize=10)
        for b in np.flatnonzero(np.diff(result.episode)) + 0.5:
            ax.axvline(b, color="grey", lw=0.5, ls=":")  # episode boundaries
    axes[0, 0].legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("checked frame (episodes left to right)")
    fig.suptitle(
        f"{Path(result.policy).name} on {Path(result.dataset).name}, {result.horizon} steps "
        f"ahead: normalised error {result.error:.2f} over {len(x)} frames "
        "(0 = perfect, ~1 = the mean)",
        fontsize=11,
    )
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


__all__ = ["DiagnoseError", "OpenLoop", "open_loop", "plot"]
