"""A classroom on one server: 30 browsers for 5 minutes while a policy runs an instruction loop
and one browser teleoperates.

The server runs in this process with roles on (a teacher passcode). The browsers are headless
websocket clients speaking viser's protocol in a child process (their own interpreter, as real
tabs are), plus `--chromium` real Chromium pages (software WebGL). One client drives: it is given
the seat and drags the teleop gizmo through viser's messages for 8 s of every 30 s cycle; at the
start of each cycle the scene is reset and the policy runs the next instruction (so the drag
takes over from it, as a person would). One client stalls: it stops reading its socket for 10 s
of every 30 s, as a frozen tab does, to show whether it slows the others.

Reported every second and summarised: late control ticks, real-time factor, server CPU [% of
one core] and resident memory [MB] (growth over the run: the slope of a line fitted to the
second half, MB per minute), websocket frames and bytes per second received by the watchers,
the watchers' frame rate while the stalled client is stalled against while it is not (the
ratio is the number to look at: these machines are noisy), and every client error.

    .venv/bin/python benchmarks/classroom_load.py [--seconds 300] [--clients 30] [--chromium 1]

Writes benchmarks/results/classroom_load.json and classroom_load.png.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

RESULTS = ROOT / "benchmarks" / "results"
CYCLE_S = 30.0  # [s] one instruction, then a teleop drag
STALL = (30.0, 10.0)  # the stalled client: every 30 s it reads nothing for 10 s
INSTRUCTIONS = (
    "put the red cube in the bin",
    "stack the red cube on the blue cube",
    "sort the cubes by colour",
)


def _clients_main(port: int, n: int, drag: dict, seconds: float, out: Any) -> None:
    """Child process: the teleop client first (so the server can give it the seat), then the
    stalled one and the watchers; a snapshot of the counters every second on `out`."""
    from tests.support.headless_client import ClientPlan, GizmoDrag, HeadlessClients

    teleop = HeadlessClients(port, 1, plans=[ClientPlan(drag=GizmoDrag(**drag))])
    teleop.wait_first_frames()
    time.sleep(2.0)
    rest = HeadlessClients(port, n - 1, plans=[ClientPlan(stall=STALL)])
    rest.wait_first_frames(60.0)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        time.sleep(1.0)
        watchers = rest.stats[1:]
        out.put(
            {
                "t": time.perf_counter() - t0,
                "watch_frames": sum(s.frames for s in watchers),
                "watch_bytes": sum(s.bytes for s in watchers),
                "stalled_frames": rest.stats[0].frames,
                "stalled_now": rest.stats[0].stalled,
                "teleop_frames": teleop.stats[0].frames,
                "errors": [e for s in teleop.stats + rest.stats for e in s.errors],
            }
        )
    rest.close()
    teleop.close()
    out.put(None)


def _chromium_pages(url: str, n: int, stop: threading.Event, seen: list[str]) -> None:
    from tests.browser import browser_pages

    try:
        with browser_pages(url, n):
            seen.append(f"{n} page(s) connected")
            stop.wait()
    except Exception as e:
        seen.append(f"chromium error: {e!r}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--clients", type=int, default=30, help="headless browsers")
    ap.add_argument("--chromium", type=int, default=1, help="real Chromium pages as well")
    ap.add_argument("--out", type=Path, default=RESULTS / "classroom_load.json")
    args = ap.parse_args()
    if args.clients < 3:
        raise SystemExit("--clients must be at least 3 (a driver, a stalled tab, a watcher)")

    from app.runtime.sim_thread import Reset
    from app.ui.panels.teleop import GIZMO
    from app.ui.playground import Playground, ServeConfig

    app = Playground(ServeConfig(port=0, teacher_passcode="bench-passcode"))
    app.start()
    proc_self = psutil.Process()
    pos, wxyz = app.teleop_panel.fk.pose(app.sim.latest().qpos)
    drag = {"name": GIZMO, "center": tuple(map(float, pos)), "wxyz": tuple(map(float, wxyz))}
    queue: Any = mp.get_context("spawn").Queue()
    child = mp.get_context("spawn").Process(
        target=_clients_main, args=(app.port, args.clients, drag, args.seconds, queue)
    )
    child.start()
    end = time.time() + 60
    while not app.server.get_clients() and time.time() < end:
        time.sleep(0.05)
    (driver_id,) = app.server.get_clients()
    assert app.access.request_control(driver_id)

    stop_pages, pages_seen = threading.Event(), []
    pages = None
    if args.chromium:
        pages = threading.Thread(
            target=_chromium_pages,
            args=(f"http://127.0.0.1:{app.port}", args.chromium, stop_pages, pages_seen),
            daemon=True,
        )
        pages.start()

    samples: list[dict] = []
    last_errors: list[str] = []
    s_prev, cycle = app.sim.stats(), -1
    proc_self.cpu_percent()
    t_start = time.perf_counter()
    try:
        while (snap := queue.get(timeout=120)) is not None:
            c = int(snap["t"] // CYCLE_S)
            if c != cycle:  # a new cycle: fresh scene, next instruction
                cycle = c
                app.sim.submit(Reset(c))
                time.sleep(0.2)
                app.runtime.run(INSTRUCTIONS[c % len(INSTRUCTIONS)])
                app.sim.set_driver(app.runtime.driver)
            s = app.sim.stats()
            samples.append(
                {
                    **{k: v for k, v in snap.items() if k != "errors"},
                    "errors": len(snap["errors"]),
                    "ticks": s.ticks - s_prev.ticks,
                    "late_ticks": s.late_ticks - s_prev.late_ticks,
                    "rtf": s.rtf,
                    "cpu_pct": proc_self.cpu_percent(),
                    "rss_mb": proc_self.memory_info().rss / 2**20,
                    "browsers": len(app.server.get_clients()),
                    "driver": app.access.driver,
                    "drags": app.teleop_panel.drags,
                }
            )
            s_prev = s
            last_errors = snap["errors"]
            if len(samples) % 30 == 0:
                r = samples[-1]
                print(
                    f"t={r['t']:5.0f} s  browsers {r['browsers']}  late {r['late_ticks']}"
                    f"  cpu {r['cpu_pct']:5.1f}%  rss {r['rss_mb']:6.0f} MB  drags {r['drags']}",
                    flush=True,
                )
    finally:
        child.join(timeout=30)
        stop_pages.set()
        if pages is not None:
            pages.join(timeout=30)
        wall = time.perf_counter() - t_start
        app.stop()
    result = summarise(samples, last_errors, args, wall, pages_seen)
    table(result)
    args.out.write_text(json.dumps(result, indent=2))
    plot(samples, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


def summarise(
    samples: list[dict], errors: list[str], args: argparse.Namespace, wall: float, pages: list
) -> dict:
    t = np.array([s["t"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    half = t >= t[-1] / 2
    slope = float(np.polyfit(t[half] / 60.0, rss[half], 1)[0]) if half.sum() > 2 else 0.0
    frames = np.array([s["watch_frames"] for s in samples], dtype=float)
    rate = np.diff(frames, prepend=frames[0]) / np.diff(t, prepend=t[0] - 1.0)
    stalled = np.array([s["stalled_now"] for s in samples])
    watchers = args.clients - 2
    ticks = sum(s["ticks"] for s in samples)
    late = sum(s["late_ticks"] for s in samples)
    return {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "load_avg_1min_end": os.getloadavg()[0],
        "seconds": wall,
        "headless_clients": args.clients,
        "chromium_pages": args.chromium,
        "chromium": pages,
        "ticks": ticks,
        "late_ticks": late,
        "late_pct": 100.0 * late / max(1, ticks),
        "late_pct_worst_second": max(100.0 * s["late_ticks"] / max(1, s["ticks"]) for s in samples),
        "rtf_min": min(s["rtf"] for s in samples),
        "cpu_pct_mean": float(np.mean([s["cpu_pct"] for s in samples])),
        "rss_mb_start": float(rss[0]),
        "rss_mb_end": float(rss[-1]),
        "rss_mb_per_min_second_half": slope,
        "watcher_frames_per_s": float(np.mean(rate[1:])) / watchers,
        "watcher_kbit_per_s": 8e-3 * samples[-1]["watch_bytes"] / t[-1] / watchers,
        "watcher_frames_per_s_while_one_stalls": float(np.mean(rate[stalled])) / watchers
        if stalled.any()
        else None,
        "watcher_frames_per_s_otherwise": float(np.mean(rate[~stalled][1:])) / watchers,
        "stalled_client_frames": samples[-1]["stalled_frames"],
        "teleop_drags": samples[-1]["drags"],
        # the last seconds' snapshots are read after the clients began to leave
        "browsers_min": min(s["browsers"] for s in samples[: max(1, len(samples) - 5)]),
        "errors": errors,
        "samples": samples,
    }


def table(r: dict) -> None:
    while_ = r["watcher_frames_per_s_while_one_stalls"]
    ratio = (while_ / r["watcher_frames_per_s_otherwise"]) if while_ is not None else float("nan")
    rows = [
        ("browsers", f"{r['headless_clients']} headless + {r['chromium_pages']} Chromium"),
        ("duration [s]", f"{r['seconds']:.0f}"),
        ("late control ticks", f"{r['late_ticks']} / {r['ticks']} ({r['late_pct']:.2f}%)"),
        ("worst second", f"{r['late_pct_worst_second']:.0f}% late"),
        ("real-time factor, min", f"{r['rtf_min']:.2f}"),
        ("server CPU, mean [% of a core]", f"{r['cpu_pct_mean']:.0f}"),
        ("server RSS start -> end [MB]", f"{r['rss_mb_start']:.0f} -> {r['rss_mb_end']:.0f}"),
        ("RSS growth, 2nd half [MB/min]", f"{r['rss_mb_per_min_second_half']:.1f}"),
        ("frames per watcher [1/s]", f"{r['watcher_frames_per_s']:.1f}"),
        ("stream per watcher [kbit/s]", f"{r['watcher_kbit_per_s']:.0f}"),
        ("watchers' frame rate while one tab stalls / otherwise", f"{ratio:.2f}"),
        ("teleop drags taken over", str(r["teleop_drags"])),
        ("fewest browsers connected", str(r["browsers_min"])),
        ("client errors", str(len(r["errors"]))),
    ]
    print("| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


def plot(samples: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [s["t"] for s in samples]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, [s["late_ticks"] for s in samples], color="#c0392b")
    axes[0].set_ylabel("late ticks / s")
    axes[1].plot(t, [s["cpu_pct"] for s in samples], color="#1e78dc")
    axes[1].set_ylabel("server CPU [%]")
    axes[2].plot(t, [s["rss_mb"] for s in samples], color="#e8641a")
    axes[2].set_ylabel("server RSS [MB]")
    axes[2].set_xlabel("time [s]")
    fig.suptitle("classroom load: headless browsers, a policy loop and one teleop driver")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
