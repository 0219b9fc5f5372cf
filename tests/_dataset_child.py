"""Child process for the SIGKILL tests: writes episodes until it is killed.

argv: DATA_DIR MODE, MODE one of
- `mid_frames`: episode 2 has 90 frames; after rendering frame 45 the child prints
  `rendered 45 of 90` and stops there (inside the append), and the parent kills it;
- `after_meta`: the process kills itself right after lerobot has bumped `meta/info.json` for
  episode 2, before `finalize()` (the point where a plain lerobot recording is lost).
Prints `saved <i>` after each saved episode and `rendering 2` when episode 2 starts.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

import mujoco
import numpy as np
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from policy.data.writer import DatasetWriter
from scenes.env import TabletopEnv
from scenes.render import CameraRenderer

KILL_AT = 45  # frame of episode 2 (of 90) at which `mid_frames` waits for the parent's kill


class StopMidEpisode(CameraRenderer):
    """Renders as usual; after frame `KILL_AT` says so and blocks until the process dies."""

    def __init__(self, model: mujoco.MjModel, size: int) -> None:
        super().__init__(model, size, size)
        self.frames = 0

    def render(self, qpos: np.ndarray, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
        out = super().render(qpos, cameras)
        self.frames += 1
        if self.frames == KILL_AT:
            print(f"rendered {KILL_AT} of 90", flush=True)
            threading.Event().wait()  # the parent kills the process here
        return out


data_dir, mode = sys.argv[1], sys.argv[2]
if mode == "after_meta":
    original = LeRobotDatasetMetadata.save_episode

    def save_then_die(self: LeRobotDatasetMetadata, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)
        if self.total_episodes == 3:
            os.kill(os.getpid(), signal.SIGKILL)

    LeRobotDatasetMetadata.save_episode = save_then_die  # type: ignore[method-assign]

writer = DatasetWriter(data_dir, "crash")
img = np.full((256, 256, 3), 90, np.uint8)
for ep in range(2):
    frames = [(np.full(6, ep, np.float32), np.zeros(6, np.float32), {"top": img, "wrist": img})]
    writer.write_episode(frames * 8, f"task {ep}")
    print("saved", ep, flush=True)
env = TabletopEnv()
n = 90 if mode == "mid_frames" else 8
qpos = np.repeat(env.snapshot().qpos[None], n, axis=0)
print("rendering 2", flush=True)
states = actions = np.zeros((n, 6))
if mode == "mid_frames":
    renderer = StopMidEpisode(env.model, writer.image_size)
    writer.write_episode_from_qpos(qpos, states, actions, "task 2", renderer=renderer)
else:
    writer.write_episode_from_qpos(qpos, states, actions, "task 2", model=env.model)
print("saved 2", flush=True)
