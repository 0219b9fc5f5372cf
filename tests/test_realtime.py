"""No thread of ours turns real-time: SVT-AV1 (lerobot's video encoder) makes the thread that
encodes SCHED_FIFO 99 when it may (as root), and on this 2-core host one such busy thread
starves the sim, the web server, Chromium and the test suite. Each case runs in a fresh
interpreter, so nothing this test process did (conftest drops the capability) hides it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ENCODE = """
import io, json, os, sys
import av, numpy as np
sys.path.insert(0, {root!r})
if {guard}:
    from policy.data.realtime import no_realtime
    no_realtime()
out = av.open(io.BytesIO(), "w", format="mp4")
stream = out.add_stream("libsvtav1", rate=30)
stream.width = stream.height = 64
stream.pix_fmt = "yuv420p"
for i in range(4):
    frame = av.VideoFrame.from_ndarray(np.full((64, 64, 3), 40 * i, np.uint8), format="rgb24")
    for packet in stream.encode(frame):
        out.mux(packet)
for packet in stream.encode():
    out.mux(packet)
out.close()
tasks = os.listdir("/proc/self/task")
print(json.dumps(sorted({{os.sched_getscheduler(int(t)) for t in tasks}})))
"""

WRITE = """
import json, os, sys
sys.path.insert(0, {root!r})
sys.path.insert(0, {tests!r})
from test_train_offline import write_dataset
from pathlib import Path
write_dataset(Path({data!r}), "rt", episodes=1, ticks=4)
print(json.dumps(sorted({{os.sched_getscheduler(int(t)) for t in os.listdir("/proc/self/task")}})))
"""


def _policies(code: str) -> list[int]:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling classes")
def test_encoding_video_leaves_every_thread_time_shared(tmp_path: Path) -> None:
    bare = _policies(ENCODE.format(root=str(ROOT), guard=False))
    if os.geteuid() == 0:  # the hazard itself, where it exists
        assert os.SCHED_FIFO in bare, "SVT-AV1 no longer turns root's threads real-time"
    assert _policies(ENCODE.format(root=str(ROOT), guard=True)) == [os.SCHED_OTHER]
    # the dataset writer guards itself, whoever calls it
    write = WRITE.format(root=str(ROOT), tests=str(ROOT / "tests"), data=str(tmp_path))
    assert _policies(write) == [os.SCHED_OTHER]
