"""CPU an idle server uses with no browser connected: camera feed gated (the app) or not.

Starts one `Playground` (scripted policy, nothing running) and measures the whole process's CPU
time (all threads, llvmpipe's rendering threads included) over `--seconds` per phase, in
alternating phases:
- `gated`: the app as it is; the UI camera feed renders only while a browser is connected;
- `always`: the feed as it was before, rendering at 4 Hz for nobody (`CameraFeed.watched` off);
- `1 client`: gated, with one headless viser client connected (the feed renders; the client's
  own thread is in the figure too).
CPU is in % of one core; the ratio is against `always` of the same run. Prints a table and
writes `benchmarks/results/idle_serve.json`.

    .venv/bin/python benchmarks/idle_serve.py [--seconds 15] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from app.ui.playground import Playground, ServeConfig  # noqa: E402
from benchmarks.host import cpu_times, steal_share  # noqa: E402
from tests.support.headless_client import HeadlessClients  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "idle_serve.json"


def cpu_pct(seconds: float) -> float:
    """This process's CPU time over the next `seconds` [% of one core]."""
    c0, t0 = time.process_time(), time.perf_counter()
    time.sleep(seconds)
    return 100.0 * (time.process_time() - c0) / (time.perf_counter() - t0)


def run(seconds: float, rounds: int) -> dict[str, Any]:
    app = Playground(ServeConfig(port=0, data_dir=Path(tempfile.mkdtemp()) / "data"))
    gate = app.cameras.watched
    app.start()
    pct: dict[str, list[float]] = {"gated": [], "always": [], "1 client": []}
    cpu0 = cpu_times()
    try:
        time.sleep(5.0)  # start-up work (meshes, first frames) out of the way
        for r in range(rounds):
            for name, watched in (("gated", gate), ("always", None)):
                app.cameras.watched = watched
                pct[name].append(cpu_pct(seconds))
            app.cameras.watched = gate
            clients = HeadlessClients(app.port, n=1)
            try:
                if not clients.wait_first_frames() or clients.stats[0].errors:
                    raise RuntimeError(f"headless client failed: {clients.stats[0].errors}")
                pct["1 client"].append(cpu_pct(seconds))
            finally:
                clients.close()
            line = "  ".join(f"{k} {v[-1]:.0f}%" for k, v in pct.items())
            print(f"round {r + 1}/{rounds}: {line}", flush=True)
        frames = app.cameras.frames
    finally:
        app.stop()
    base = statistics.median(pct["always"])
    return {
        "what": "process CPU of an idle Playground, % of one core, per phase",
        "seconds_per_phase": seconds,
        "rounds": rounds,
        "cpus": os.cpu_count(),
        "started_load_avg": os.getloadavg(),
        "cpu_steal_share": steal_share(cpu0, cpu_times()),
        "feed_frames_rendered": frames,
        "results": {
            k: {
                "median_pct": statistics.median(v),
                "pct": v,
                "ratio_to_always": statistics.median(v) / base,
            }
            for k, v in pct.items()
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="per phase [s] (default 15)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.seconds <= 0 or args.rounds < 1:
        ap.error("--seconds must be > 0 and --rounds >= 1")
    report = run(args.seconds, args.rounds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print("| feed | CPU [% of a core] | ratio to always |\n|---|---|---|")
    for k, r in report["results"].items():
        print(f"| {k} | {r['median_pct']:.0f} | {r['ratio_to_always']:.2f} |")
    print(f"CPU stolen by the hypervisor: {report['cpu_steal_share']:.0%}; wrote {args.out}")


if __name__ == "__main__":
    main()
