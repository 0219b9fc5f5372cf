"""Child process for the recorder SIGKILL test: a running playground server records through its
record panel (the buttons' own methods) until it is killed.

argv: DATA_DIR MODE, MODE one of
- `recording`: episode 1 is being recorded when the parent kills the server;
- `saving`: episode 1 (90 frames) is being saved; after rendering frame 45 the save prints
  `rendered 45 of 90` and stops there (inside the append) until the parent kills the server.
Prints `saved 0` once episode 0 is in the dataset, then `recording 1` or `saving 1`.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np

from app.ui.playground import Playground, ServeConfig
from policy.data.writer import DatasetWriter

KILL_AT = 45  # frame of episode 1 (of 90) at which `saving` waits for the parent's kill

data_dir, mode = Path(sys.argv[1]), sys.argv[2]
app = Playground(ServeConfig(host="127.0.0.1", port=0, data_dir=data_dir))
app.start()
panel, rec = app.record_panel, app.recorder


def record(task: str, frames: int) -> None:
    rec.max_frames = frames
    panel.task.value = task
    panel.start()
    app.teleop.jog(np.array([0.0, 0.0, 0.02]))
    while rec.frames < frames:
        time.sleep(0.05)


def stop_mid_episode() -> None:
    """From now on, a save renders as usual but, after frame `KILL_AT` of a 90-frame episode,
    says so and blocks until the process dies (the recorder's own renderer does the work)."""
    write = DatasetWriter.write_episode_from_qpos

    def write_then_stop(self: DatasetWriter, qpos, *args, renderer=None, **kwargs):
        assert renderer is not None, "the recorder renders with its own renderer"
        render, frames = renderer.render, [0]

        def render_then_stop(q: np.ndarray, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
            out = render(q, cameras)
            frames[0] += 1
            if frames[0] == KILL_AT:
                print(f"rendered {KILL_AT} of 90", flush=True)
                threading.Event().wait()  # the parent kills the process here
            return out

        renderer.render = render_then_stop
        return write(self, qpos, *args, renderer=renderer, **kwargs)

    DatasetWriter.write_episode_from_qpos = write_then_stop  # type: ignore[method-assign]


app.teleop_panel.take_over()
panel.dataset.value = "crash"
record("task 0", 10)
panel.stop()
panel.save()
assert rec.job is not None
rec.job.wait(300)
print("saved 0", flush=True)
if mode == "recording":
    record("task 1", 15)  # the recording goes on (max_frames only caps the buffer)
    print("recording 1", flush=True)
    time.sleep(600)  # killed meanwhile
stop_mid_episode()
record("task 1", 90)
panel.stop()
panel.save()
print("saving 1", flush=True)
rec.job.wait(600)
print("saved 1", flush=True)
