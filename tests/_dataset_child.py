"""Child process for the SIGKILL tests: writes episodes until it is killed.

argv: DATA_DIR MODE, MODE one of
- `mid_frames`: episode 2 renders 90 frames (slow); the parent kills it meanwhile;
- `after_meta`: the process kills itself right after lerobot has bumped `meta/info.json` for
  episode 2, before `finalize()` (the point where a plain lerobot recording is lost).
Prints `saved <i>` after each saved episode and `rendering 2` when episode 2 starts.
"""

from __future__ import annotations

import os
import signal
import sys

import numpy as np
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from policy.data.writer import DatasetWriter
from scenes.env import TabletopEnv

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
writer.write_episode_from_qpos(qpos, np.zeros((n, 6)), np.zeros((n, 6)), "task 2", model=env.model)
print("saved 2", flush=True)
