"""Hostile browsers in a classroom: N honest headless browsers watch a policy loop while M
hostile ones attack the server over viser's own protocol, in alternating phases of one run.

The server (roles on, a teacher passcode) runs in this process; the honest browsers (watch
only, counting frames) and the hostile ones each run in a child process of their own, as real
tabs would. The run is cut into blocks of `--block` seconds: in odd blocks the hostile browsers
attack, in even ones they are silent (still connected), so the honest browsers' frame rate with
and without an attack is measured in the same run, on the same (noisy, shared) host.

What a hostile browser does, learning every control's uuid from what the server sends it (no
server internals): NaN / inf / 1e308 / wrong types to every number, slider and checkbox;
properties a stock client never sends (`update_cb`, `removed`, ...) to every control; markup and
oversized text to every text box; button floods; gizmo drags with NaN poses; wrong passcodes;
share-tunnel and upload requests; and, now and then, an undecodable frame, after which the
server closes its connection and it reconnects.

Reported: late control ticks and ticks per phase, server restarts (the sim thread dying, or the
page not served: must be 0), what the inbound filter refused per kind, wrong-passcode and
rate-limit refusals, hostile messages sent and reconnects, the honest browsers' frames per
second in each phase and their ratio, server CPU, and every honest client error.

    .venv/bin/python benchmarks/hostile_clients.py [--honest 30] [--hostile 5] [--seconds 300]
        [--block 30] [--rate 40]

Writes benchmarks/results/hostile_clients.json and prints a table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import random
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

RESULTS = ROOT / "benchmarks" / "results"
PASSCODE = "bench-hostile-passcode"
GIZMO = "/teleop/target"
INSTRUCTIONS = (
    "put the red cube in the bin",
    "stack the red cube on the blue cube",
    "sort the cubes by colour",
)
NAN, INF = float("nan"), float("inf")
NUMBERS = (NAN, INF, -INF, 1e308, -1e308, "7", None, [1, 2], True)
PROPS = ({"update_cb": []}, {"removed": True}, {"visible": False}, {"options": ["x"]})
MARKUP = ("<img src=x onerror=alert(1)>", "<style>body{display:none}</style>", "x" * 5000)
GARBAGE_SHARE = 0.005  # of a hostile browser's messages: undecodable (the server closes it)


# ---- the honest browsers (child process) ---------------------------------------------------
def _honest_main(port: int, n: int, seconds: float, out: Any) -> None:
    from tests.support.headless_client import HeadlessClients

    clients = HeadlessClients(port, n)
    clients.wait_first_frames(120.0)
    out.put({"ready": True})
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        time.sleep(1.0)
        out.put(
            {
                "t": time.perf_counter() - t0,
                "frames": [s.frames for s in clients.stats],
                "errors": [e for s in clients.stats for e in s.errors],
            }
        )
    clients.close()
    out.put(None)


# ---- the hostile browsers (child process) --------------------------------------------------
def _decode(frame: bytes) -> list[dict]:
    from tests.support.wire_client import decode

    return decode(frame)


class _Attacker:
    """One hostile browser: connects, learns the controls from what it is sent, attacks while
    `attacking()` is true, reconnects whenever the server closes it."""

    def __init__(self, url: str, rate_hz: float, seed: int, sent: Counter, reconnects: list):
        self.url, self.rate_hz = url, rate_hz
        self.rng = random.Random(seed)
        self.sent, self.reconnects = sent, reconnects
        self.controls: dict[str, list[str]] = {}  # message type -> uuids

    def _learn(self, messages: list[dict]) -> None:
        for m in messages:
            t, uuid = m.get("type", ""), m.get("uuid")
            if t.startswith("Gui") and t.endswith("Message") and isinstance(uuid, str):
                kind = t[3:-7]  # GuiSliderMessage -> Slider
                if kind in ("Slider", "Number", "Text", "Button", "Dropdown", "Checkbox"):
                    self.controls.setdefault(kind, [])
                    if uuid not in self.controls[kind]:
                        self.controls[kind].append(uuid)

    def _one(self) -> tuple[str, dict | bytes]:
        """A random attack message and its kind."""
        r, c = self.rng, self.controls
        kind = r.choice(
            ("number", "number", "prop", "markup", "click", "gizmo", "passcode", "blocked")
        )
        if r.random() < GARBAGE_SHARE:
            kind = "garbage"
        gui = "GuiUpdateMessage"
        if kind == "number" and (c.get("Slider") or c.get("Number")):
            uuid = r.choice(c.get("Slider", []) + c.get("Number", []))
            return kind, {"type": gui, "uuid": uuid, "updates": {"value": r.choice(NUMBERS)}}
        if kind == "prop" and c:
            uuid = r.choice(r.choice(list(c.values())))
            return kind, {"type": gui, "uuid": uuid, "updates": dict(r.choice(PROPS))}
        if kind == "markup" and c.get("Text"):
            uuid = r.choice(c["Text"])
            return kind, {"type": gui, "uuid": uuid, "updates": {"value": r.choice(MARKUP)}}
        if kind == "click" and c.get("Button"):
            uuid = r.choice(c["Button"])
            return kind, {"type": gui, "uuid": uuid, "updates": {"value": True}}
        if kind == "passcode" and c.get("Text"):
            guess = "".join(r.choice("ABCDEFGH23456789") for _ in range(10))
            return kind, {"type": gui, "uuid": r.choice(c["Text"]), "updates": {"value": guess}}
        if kind == "gizmo":
            return kind, {
                "type": "TransformControlsUpdateMessage",
                "name": GIZMO,
                "owner": "",
                "position": [NAN, 0.0, r.choice((INF, 1e308, 0.2))],
                "wxyz": [1.0, 0.0, 0.0, 0.0],
            }
        if kind == "garbage":
            return kind, b"\x00\xffnot msgpack"
        return "blocked", {"type": "ShareUrlRequest"}

    async def run(self, attacking: Any, stop: Any) -> None:
        import msgspec
        import viser
        from websockets.asyncio.client import connect

        from tests.support.wire_client import CAMERA

        while not stop.is_set():
            try:
                async with connect(
                    self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None
                ) as ws:
                    await ws.send(msgspec.msgpack.encode(CAMERA))
                    reader = asyncio.create_task(self._read(ws))
                    dt = 1.0 / self.rate_hz
                    while not stop.is_set():
                        if attacking.is_set() and self.controls:
                            kind, msg = self._one()
                            data = msg if isinstance(msg, bytes) else msgspec.msgpack.encode(msg)
                            await ws.send(data)
                            self.sent[kind] += 1
                        await asyncio.sleep(dt)
                    reader.cancel()
            except Exception:  # closed by the server (garbage, refused): connect again
                pass
            if not stop.is_set():
                self.reconnects.append(time.time())
                await asyncio.sleep(0.5)

    async def _read(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            async for frame in ws:
                if isinstance(frame, bytes):
                    self._learn(_decode(frame))
        except ConnectionClosed:
            pass  # the sender loop sees it too and reconnects


def _hostile_main(port: int, m: int, rate_hz: float, control: Any, out: Any) -> None:
    import threading

    sent: Counter = Counter()
    reconnects: list[float] = []
    attacking, stop = threading.Event(), threading.Event()

    def listen() -> None:  # "attack" / "quiet" / "stop" from the parent
        while (cmd := control.get()) != "stop":
            (attacking.set if cmd == "attack" else attacking.clear)()
        stop.set()

    threading.Thread(target=listen, daemon=True).start()

    class _Flag:  # asyncio-side view of a threading.Event
        def __init__(self, ev: threading.Event) -> None:
            self.ev = ev

        def is_set(self) -> bool:
            return self.ev.is_set()

    async def main() -> None:
        url = f"ws://127.0.0.1:{port}"
        attackers = [_Attacker(url, rate_hz, i, sent, reconnects) for i in range(m)]
        await asyncio.gather(*(a.run(_Flag(attacking), _Flag(stop)) for a in attackers))

    asyncio.run(main())
    out.put({"sent": dict(sent), "reconnects": len(reconnects)})


# ---- the run -------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--honest", type=int, default=30, help="honest headless browsers")
    ap.add_argument("--hostile", type=int, default=5, help="hostile headless browsers")
    ap.add_argument("--seconds", type=float, default=300.0, help="duration of the run [s]")
    ap.add_argument("--block", type=float, default=30.0, help="[s] per quiet / attack phase")
    ap.add_argument("--rate", type=float, default=40.0, help="[msg/s] per hostile browser")
    ap.add_argument("--out", type=Path, default=RESULTS / "hostile_clients.json")
    args = ap.parse_args()

    import logging

    from app.runtime.sim_thread import Reset
    from app.ui.playground import Playground, ServeConfig

    logging.basicConfig()
    logging.getLogger().setLevel(logging.ERROR)  # the hostile browsers' refusals are counted
    app = Playground(ServeConfig(port=0, teacher_passcode=PASSCODE))
    app.start()
    proc = psutil.Process()
    ctx = mp.get_context("spawn")
    honest_q, hostile_q, control = ctx.Queue(), ctx.Queue(), ctx.Queue()
    honest = ctx.Process(
        target=_honest_main, args=(app.port, args.honest, args.seconds + 5, honest_q)
    )
    hostile = ctx.Process(
        target=_hostile_main, args=(app.port, args.hostile, args.rate, control, hostile_q)
    )
    honest.start()
    assert honest_q.get(timeout=300) == {"ready": True}
    hostile.start()
    time.sleep(5.0)  # the hostile browsers connect and learn the controls

    phases: list[dict] = []
    restarts, last_frames, errors = 0, None, []
    base = dict(app.inbound.rejections)
    proc.cpu_percent()
    t0 = time.perf_counter()
    block = -1
    sample: dict | None = None
    try:
        while time.perf_counter() - t0 < args.seconds:
            b = int((time.perf_counter() - t0) // args.block)
            if b != block:  # a new phase: fresh scene, next instruction, attack on or off
                if sample is not None:
                    phases.append(_close_phase(app, proc, sample, last_frames))
                block = b
                attack = b % 2 == 1
                control.put("attack" if attack else "quiet")
                app.sim.submit(Reset(b))
                time.sleep(0.2)
                app.runtime.run(INSTRUCTIONS[b % len(INSTRUCTIONS)])
                app.sim.set_driver(app.runtime.driver)
                sample = _open_phase(app, attack, last_frames)
            snap = honest_q.get(timeout=60)
            if snap is None:
                break
            last_frames = (snap["t"], sum(snap["frames"]))
            errors = snap["errors"]
            sample["frames_end"] = last_frames  # type: ignore[index]
            if not app.sim.is_alive() or not _serves(app.port):
                restarts += 1
        if sample is not None:
            phases.append(_close_phase(app, proc, sample, last_frames))
    finally:
        control.put("stop")
        hostile_result = hostile_q.get(timeout=60)
        honest.join(timeout=60)
        hostile.join(timeout=30)
        wall = time.perf_counter() - t0
        rejections = {k: v - base.get(k, 0) for k, v in app.inbound.rejections.items()}
        rejections["origin"] = app.origin.refused
        rejections["wrong passcode"] = app.access.wrong_passcodes
        for action, n in app.gate.rate_refusals.items():
            rejections[f"rate limit: {action}"] = n
        app.stop()
    result = _summary(args, phases, restarts, rejections, hostile_result, errors, wall)
    _table(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


def _serves(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            return r.status == 200
    except OSError:
        return False


def _open_phase(app: Any, attack: bool, frames: tuple[float, int] | None) -> dict:
    s = app.sim.stats()
    return {
        "attack": attack,
        "ticks0": s.ticks,
        "late0": s.late_ticks,
        "frames0": frames,
        "frames_end": frames,
    }


def _close_phase(app: Any, proc: Any, p: dict, frames: tuple[float, int] | None) -> dict:
    s = app.sim.stats()
    (t0, f0), (t1, f1) = p["frames0"] or (0.0, 0), p["frames_end"] or (0.0, 0)
    return {
        "attack": p["attack"],
        "ticks": s.ticks - p["ticks0"],
        "late_ticks": s.late_ticks - p["late0"],
        "honest_frames": f1 - f0,
        "seconds": t1 - t0,
        "cpu_pct": proc.cpu_percent(),
        "browsers": len(app.server.get_clients()),
        "sim_errors": app.sim.errors,
    }


def _summary(
    args: Any, phases: list[dict], restarts: int, rejections: dict, hostile: dict, errors, wall
) -> dict:
    def fps(attack: bool) -> float:
        ph = [p for p in phases if p["attack"] is attack and p["seconds"] > 0]
        frames = sum(p["honest_frames"] for p in ph)
        secs = sum(p["seconds"] for p in ph)
        return frames / secs / args.honest if secs else float("nan")

    def late(attack: bool) -> tuple[int, int]:
        ph = [p for p in phases if p["attack"] is attack]
        return sum(p["late_ticks"] for p in ph), sum(p["ticks"] for p in ph)

    quiet, attack = fps(False), fps(True)
    return {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1min_end": os.getloadavg()[0],
        },
        "honest": args.honest,
        "hostile": args.hostile,
        "seconds": wall,
        "block_s": args.block,
        "hostile_rate_hz": args.rate,
        "server_restarts": restarts,
        "late_ticks_quiet": late(False),
        "late_ticks_attack": late(True),
        "honest_fps_quiet": quiet,
        "honest_fps_attack": attack,
        "honest_fps_ratio": attack / quiet if quiet else float("nan"),
        "rejected_by_kind": dict(sorted(rejections.items())),
        "hostile_sent_by_kind": hostile.get("sent", {}),
        "hostile_reconnects": hostile.get("reconnects", 0),
        "honest_errors": errors,
        "phases": phases,
    }


def _table(r: dict) -> None:
    lq, tq = r["late_ticks_quiet"]
    la, ta = r["late_ticks_attack"]
    rows = [
        ("browsers", f"{r['honest']} honest + {r['hostile']} hostile"),
        ("duration [s]", f"{r['seconds']:.0f} ({r['block_s']:.0f} s phases)"),
        ("server restarts", str(r["server_restarts"])),
        ("late ticks, quiet phases", f"{lq} / {tq} ({100 * lq / max(1, tq):.2f}%)"),
        ("late ticks, attack phases", f"{la} / {ta} ({100 * la / max(1, ta):.2f}%)"),
        ("honest frames per browser [1/s], quiet", f"{r['honest_fps_quiet']:.2f}"),
        ("honest frames per browser [1/s], attack", f"{r['honest_fps_attack']:.2f}"),
        ("attack / quiet frame rate", f"{r['honest_fps_ratio']:.2f}"),
        ("hostile messages sent", str(sum(r["hostile_sent_by_kind"].values()))),
        ("hostile reconnects", str(r["hostile_reconnects"])),
        ("honest client errors", str(len(r["honest_errors"]))),
    ]
    rows += [(f"refused: {k}", str(v)) for k, v in r["rejected_by_kind"].items()]
    print("| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
