"""Teleop + recording benchmark: does the 30 Hz control tick hold while recording, how fast does
a gizmo target reach the joint command, and how long does saving an episode take?

Runs the app's own pieces without a browser: `SimThread` + `TeleopDriver` (following a target
that circles at 20 Hz, the rate a browser sends gizmo updates), the UI `CameraFeed` rendering
both cameras at 256x256 (the live preview), and the `Recorder`. Phases:
1. record `--seconds` of teleop: late ticks while recording;
2. save that episode (render-after + AV1 encoding on a worker) while the sim keeps running:
   save time and late ticks meanwhile;
3. `--samples` gizmo targets sent at random moments: control ticks until the command uses it.

    MUJOCO_GL=egl .venv/bin/python benchmarks/teleop_record.py [--seconds 20] [--samples 200]

Writes a table to stdout and JSON to `benchmarks/results/teleop_record.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from app.runtime.recorder import Recorder  # noqa: E402
from app.runtime.sim_thread import SimThread  # noqa: E402
from app.runtime.teleop import TeleopDriver  # noqa: E402
from app.ui.camera_feed import CameraFeed  # noqa: E402
from scenes.env import TabletopEnv  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "teleop_record.json"


class Circler:
    """Sends a gizmo target circling the start pose (radius [m], period [s]) at `rate_hz`."""

    def __init__(self, driver: TeleopDriver, center: np.ndarray, wxyz: np.ndarray) -> None:
        self.driver, self.center, self.wxyz = driver, center, wxyz
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self, radius: float = 0.04, period: float = 4.0, rate_hz: float = 20.0) -> None:
        t0 = time.perf_counter()
        while not self._halt.wait(1.0 / rate_hz):
            a = 2 * np.pi * (time.perf_counter() - t0) / period
            offset = radius * np.array([np.cos(a) - 1.0, np.sin(a), 0.5 * np.sin(a)])
            self.driver.set_target(self.center + offset, self.wxyz)

    def __enter__(self) -> Circler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self._thread.join()


def late_during(sim: SimThread, fn) -> tuple[int, int, float]:
    """Run `fn()`; (ticks, late ticks, wall seconds) of the sim meanwhile."""
    s0, t0 = sim.stats(), time.perf_counter()
    fn()
    s1 = sim.stats()
    return s1.ticks - s0.ticks, s1.late_ticks - s0.late_ticks, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    ap.add_argument("--samples", type=int, default=200, help="latency samples")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--no-save", action="store_true", help="skip the save phase (keeps its old result)"
    )
    args = ap.parse_args()

    env = TabletopEnv()
    sim = SimThread(env)
    driver = TeleopDriver(env.model)
    sim.set_driver(driver)
    feed_frames = [0]
    feed = CameraFeed(
        env.model,
        sim,
        on_frame=lambda images: feed_frames.__setitem__(0, feed_frames[0] + 1),
        on_error=lambda msg: print("camera feed error:", msg),
        rate_hz=4.0,
        size=256,
    )
    data_dir = Path(tempfile.mkdtemp(prefix="teleop-bench-"))
    recorder = Recorder(sim, data_dir)
    sim.start()
    feed.start()
    time.sleep(1.0)
    center, wxyz = driver.tcp_pose()
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    result: dict[str, object] = {"cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    sim.set_driver(None)  # baseline: the arm holds, no IK, the preview renders
    ticks, late, wall = late_during(sim, lambda: time.sleep(min(10.0, args.seconds)))
    result["baseline_hold"] = {
        "seconds": wall,
        "ticks": ticks,
        "late_ticks": late,
        "late_pct": 100.0 * late / max(1, ticks),
        "tick_ms_p95": sim.stats().tick_ms_p95,
    }
    sim.set_driver(driver)
    feed_frames[0] = 0
    with Circler(driver, center, wxyz):
        recorder.start("circle the gripper")
        ticks, late, wall = late_during(sim, lambda: time.sleep(args.seconds))
        ep = recorder.stop()
        result["recording"] = {
            "seconds": wall,
            "ticks": ticks,
            "late_ticks": late,
            "late_pct": 100.0 * late / max(1, ticks),
            "frames": ep.frames,
            "preview_frames": feed_frames[0],
            "tick_ms_p95": sim.stats().tick_ms_p95,
        }
        if args.no_save:
            result["save"] = {**old.get("save", {}), "from_previous_run": True}
    if not args.no_save:
        job = recorder.save("bench")
        ticks, late, wall = late_during(sim, lambda: job.wait(3600))
        t = job.timing
        assert t is not None
        result["save"] = {
            "frames": t.frames,
            "total_s": t.total_s,
            "render_s": t.render_s,
            "frames_s": t.frames_s,
            "encode_s": t.encode_s,
            "ticks_meanwhile": ticks,
            "late_ticks_meanwhile": late,
            "late_pct_meanwhile": 100.0 * late / max(1, ticks),
            "load_avg_1min_after": os.getloadavg()[0],
        }
    lat_ticks, lat_ms = [], []
    rng = np.random.default_rng(0)
    for _ in range(args.samples):
        time.sleep(rng.uniform(0.02, 0.08))
        started = driver.ticks_run  # ticks begun before the target arrives (conservative)
        t_arrival = time.perf_counter()
        seq = driver.set_target(center + rng.uniform(-0.02, 0.02, 3), wxyz)
        while driver.status().applied_seq < seq:
            time.sleep(0.0005)
        lat_ms.append(1e3 * (time.perf_counter() - t_arrival))
        lat_ticks.append(driver.status().applied_tick - started)  # 1 = the next tick
    result["latency"] = {
        "samples": args.samples,
        "ticks_max": int(np.max(lat_ticks)),
        "ticks_mean": float(np.mean(lat_ticks)),
        "within_one_tick_pct": 100.0 * float(np.mean(np.array(lat_ticks) <= 1)),
        "wall_ms_mean": float(np.mean(lat_ms)),
        "wall_ms_p95": float(np.percentile(lat_ms, 95)),
    }
    feed.stop()
    feed._thread.join(5.0)  # its GL context must close before the interpreter exits
    sim.stop()
    sim.join(2.0)

    r, s, la = result["recording"], result["save"], result["latency"]
    b = result["baseline_hold"]
    print(f"machine: {result['cpus']} cpus, load avg {result['load_avg_1min']:.1f}")
    print("| measure | value | target |\n|---|---|---|")
    print(
        f"| late ticks, arm holding (baseline) | {b['late_ticks']} / {b['ticks']} "
        f"({b['late_pct']:.2f} %), tick work p95 {b['tick_ms_p95']:.1f} ms | - |"
    )
    print(
        f"| late ticks while recording | {r['late_ticks']} / {r['ticks']} "
        f"({r['late_pct']:.2f} %), tick work p95 {r['tick_ms_p95']:.1f} ms | <= 1 % |"
    )
    print(
        f"| late ticks while saving | {s['late_ticks_meanwhile']} / {s['ticks_meanwhile']} "
        f"({s['late_pct_meanwhile']:.2f} %) | - |"
    )
    print(
        f"| gizmo -> command [ticks] | max {la['ticks_max']}, mean {la['ticks_mean']:.2f}, "
        f"{la['within_one_tick_pct']:.0f} % within 1 | <= 1 |"
    )
    print(
        f"| gizmo -> command [ms] | mean {la['wall_ms_mean']:.1f}, p95 {la['wall_ms_p95']:.1f}"
        " | - |"
    )
    print(
        f"| save {s['frames']} frames ({args.seconds:.0f} s) | {s['total_s']:.1f} s (render "
        f"{s['render_s']:.1f}, frames {s['frames_s']:.1f}, encode {s['encode_s']:.1f}) | report |"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
