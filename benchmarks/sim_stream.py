"""Sim + streaming under load: control ticks held, late ticks, real-time factor, with 0, 1 and
10 connected headless clients (viser's websocket protocol), plus one real Chromium page load.

Run: `.venv/bin/python benchmarks/sim_stream.py [--seconds 20]`. Prints a table and writes
`benchmarks/results/sim_stream.json`. Ratios to the 0-client run are the comparable numbers;
absolute figures depend on what else the machine runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.ui.playground import Playground, ServeConfig  # noqa: E402
from tests.support.headless_client import HeadlessClients  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def run_case(n_clients: int, seconds: float) -> dict:
    app = Playground(ServeConfig(port=0))
    app.start()
    clients = None
    try:
        if n_clients:
            clients = HeadlessClients(app.port, n_clients)
            clients.wait_first_frames()
        time.sleep(1.0)  # settle
        s0 = app.sim.stats()
        t0 = time.perf_counter()
        bytes0 = sum(c.bytes for c in clients.stats) if clients else 0
        time.sleep(seconds)
        s1 = app.sim.stats()
        wall = time.perf_counter() - t0
        ticks = s1.ticks - s0.ticks
        late = s1.late_ticks - s0.late_ticks
        sent = (sum(c.bytes for c in clients.stats) - bytes0) if clients else 0
        return {
            "clients": n_clients,
            "wall_s": round(wall, 2),
            "ticks": ticks,
            "tick_rate_hz": round(ticks / wall, 2),
            "late_ticks": late,
            "late_pct": round(100.0 * late / max(ticks, 1), 2),
            "rtf": round(s1.rtf, 3),
            "tick_ms_p95": round(s1.tick_ms_p95, 2),
            "stream_kbps_per_client": round(8e-3 * sent / wall / max(n_clients, 1), 1),
            "first_frame_s": (
                round(max(c.first_frame_s or 0 for c in clients.stats), 3) if clients else None
            ),
            "errors": sum(len(c.errors) for c in clients.stats) if clients else 0,
            "mesh_bytes": app.streamer.mesh_bytes,
        }
    finally:
        if clients:
            clients.close()
        app.stop()


def page_load() -> dict:
    """Seconds from navigation until the arm's bodies are in a real Chromium page's scene."""
    from tests.browser import browser_page, chromium_available, scene_node_names

    if not chromium_available():
        return {"page_load_s": None, "note": "no /usr/bin/chromium"}
    app = Playground(ServeConfig(port=0))
    app.start()
    try:
        t0 = time.perf_counter()
        with browser_page(f"http://127.0.0.1:{app.port}") as page:
            connected = time.perf_counter() - t0
            while "/world/so100.Moving_Jaw" not in scene_node_names(page):
                time.sleep(0.05)
            loaded = time.perf_counter() - t0
        return {"connected_s": round(connected, 2), "page_load_s": round(loaded, 2)}
    finally:
        app.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--clients", type=int, nargs="+", default=[0, 1, 10])
    args = ap.parse_args()
    rows = [run_case(n, args.seconds) for n in args.clients]
    base = rows[0]
    for r in rows:
        r["late_pct_minus_baseline"] = round(r["late_pct"] - base["late_pct"], 2)
        r["tick_rate_ratio"] = round(r["tick_rate_hz"] / base["tick_rate_hz"], 3)
    page = page_load()
    print(f"meshes sent once: {base['mesh_bytes'] / 1e6:.2f} MB; page load: {page}")
    cols = [
        "clients",
        "tick_rate_hz",
        "tick_rate_ratio",
        "late_ticks",
        "late_pct",
        "rtf",
        "tick_ms_p95",
        "stream_kbps_per_client",
        "first_frame_s",
        "errors",
    ]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols))
    RESULTS.mkdir(exist_ok=True)
    out = {"cases": rows, "page": page, "seconds": args.seconds}
    (RESULTS / "sim_stream.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
