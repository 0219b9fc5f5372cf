"""Child process for the recorder SIGKILL test: a running playground server records through its
record panel (the buttons' own methods) until it is killed.

argv: DATA_DIR MODE, MODE one of
- `recording`: episode 1 is being recorded when the parent kills the server;
- `saving`: episode 1 (90 frames) is being rendered and written when the parent kills it.
Prints `saved 0` once episode 0 is in the dataset, then `recording 1` or `saving 1`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from app.ui.playground import Playground, ServeConfig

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
record("task 1", 90)
panel.stop()
panel.save()
print("saving 1", flush=True)
rec.job.wait(600)
print("saved 1", flush=True)
