"""Save time of one 20 s episode (600 frames at 30 Hz, cameras top + wrist at 256 x 256).

Records sim state for 600 control ticks of a real `TabletopEnv` (a slow sweep of the arm), then
saves it through `policy.data.writer.DatasetWriter` the way the browser recorder does (render after
recording), and, for comparison, from already rendered frames with sequential and parallel
(process pool) video encoding. Prints a table [s] and writes benchmarks/results/save_episode.json.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/save_episode.py [--ticks 600]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from policy.data.writer import DatasetWriter, EpisodeTiming, Frame  # noqa: E402
from policy.features import CAMERAS, FPS, IMAGE_SIZE  # noqa: E402
from scenes.env import TabletopEnv  # noqa: E402
from scenes.render import CameraRenderer  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "save_episode.json"


def record(env: TabletopEnv, ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos (T, nq), states (T, 6), actions (T, 6)) of a sweep of shoulder and elbow."""
    env.reset(0)
    home = env.target()
    qpos, states, actions = [], [], []
    for t in range(ticks):
        s = np.sin(2 * np.pi * t / ticks)
        target = home + np.array([30 * s, 15 * s, -20 * s, 10 * s, 0, 40 * (s > 0)])
        states.append(env.joints())
        actions.append(target)
        env.step(target)
        qpos.append(env.snapshot().qpos)
    return np.array(qpos), np.array(states), np.array(actions)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=20 * FPS, help="frames per episode")
    args = ap.parse_args()
    env = TabletopEnv()
    t0 = time.perf_counter()
    qpos, states, actions = record(env, args.ticks)
    record_s = time.perf_counter() - t0
    rows: dict[str, EpisodeTiming] = {}
    with tempfile.TemporaryDirectory() as tmp:
        writer = DatasetWriter(tmp, "bench")
        rows["render-after (recorder path)"] = writer.write_episode_from_qpos(
            qpos, states, actions, "sweep the arm", model=env.model
        )
        renderer = CameraRenderer(env.model, IMAGE_SIZE, IMAGE_SIZE)
        frames = [
            Frame(s, a, renderer.render(q, CAMERAS))
            for q, s, a in zip(qpos, states, actions, strict=True)
        ]
        renderer.close()
        rows["frames given, sequential encode"] = writer.write_episode(frames, "sweep the arm")
        parallel = DatasetWriter(tmp, "bench", parallel_encoding=True)
        rows["frames given, parallel encode"] = parallel.write_episode(frames, "sweep the arm")
        size_mb = sum(p.stat().st_size for p in Path(tmp, "bench").rglob("*") if p.is_file()) / 1e6
        shutil.rmtree(Path(tmp, "bench"))
    print(
        f"{args.ticks} frames, {len(CAMERAS)} cameras at {IMAGE_SIZE}x{IMAGE_SIZE}; "
        f"recording the sim state took {record_s:.2f} s; dataset of 3 episodes {size_mb:.1f} MB"
    )
    print(f"{'variant':34s} {'render s':>9s} {'frames s':>9s} {'encode s':>9s} {'total s':>8s}")
    for name, r in rows.items():
        print(f"{name:34s} {r.render_s:9.2f} {r.frames_s:9.2f} {r.encode_s:9.2f} {r.total_s:8.2f}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "frames": args.ticks,
                "cameras": list(CAMERAS),
                "image_size": IMAGE_SIZE,
                "cpu_count": os.cpu_count(),
                "load_average_1_5_15": os.getloadavg(),  # other work on the machine skews timings
                "machine": platform.processor() or platform.machine(),
                "record_state_s": record_s,
                "dataset_mb": size_mb,
                "variants": {k: v._asdict() for k, v in rows.items()},
            },
            indent=2,
        )
    )
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
