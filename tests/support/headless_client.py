"""Headless browsers for tests and benchmarks: websocket clients that speak viser's protocol.

Each client connects the way the stock Viser client does (subprotocol `viser-v<version>`),
receives the scene and every update, and counts frames and bytes. By default it sends nothing
more, so it behaves like a spectator tab that renders instantly. A `ClientPlan` makes one read
slowly (stop reading for a while, as a stalled tab does) or drag the teleop gizmo the way the
browser does (drag start, pose updates at `rate_hz`, drag end).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass, field

import msgspec
import viser
from viser import _messages
from websockets.asyncio.client import connect

#: What a browser tab reports first; viser counts a client as connected once it has one.
_CAMERA = _messages.ViewerCameraMessage(
    wxyz=(1.0, 0.0, 0.0, 0.0),
    position=(0.75, -0.55, 0.45),
    fov=1.0,
    near=0.01,
    far=100.0,
    image_height=720,
    image_width=1280,
    look_at=(0.18, 0.0, 0.05),
    up_direction=(0.0, 0.0, 1.0),
)


@dataclass
class ClientStats:
    frames: int = 0
    bytes: int = 0
    first_frame_s: float | None = None  # [s] from connect to the first frame
    stalled: bool = False  # not reading its socket right now (a `ClientPlan.stall`)
    errors: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class GizmoDrag:
    """Drag the transform gizmo `name` on a circle of `radius` [m] around `center` (3,) [m]
    (orientation `wxyz`) for `drag_s` [s] at the start of every `period_s` [s] window that
    begins `offset_s` [s] into it, sending poses at `rate_hz` (the browser sends about 20 Hz)."""

    name: str
    center: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    radius: float = 0.03
    period_s: float = 30.0
    offset_s: float = 20.0
    drag_s: float = 8.0
    rate_hz: float = 20.0


@dataclass(frozen=True)
class ClientPlan:
    """What one headless client does besides receiving: `stall` = (every [s], for [s]) it stops
    reading its socket; `drag` moves the gizmo."""

    stall: tuple[float, float] | None = None
    drag: GizmoDrag | None = None


def _encode(message: _messages.Message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


async def _drag_loop(ws, plan: GizmoDrag, stop: asyncio.Event, t0: float) -> None:
    """Send drag start / updates / end in each period's window (from the client's clock)."""
    dt = 1.0 / plan.rate_hz
    while not stop.is_set():
        phase = (time.perf_counter() - t0) % plan.period_s
        if not plan.offset_s <= phase < plan.offset_s + plan.drag_s:
            await asyncio.sleep(dt)
            continue
        await ws.send(_encode(_messages.TransformControlsDragStartMessage(name=plan.name)))
        start = time.perf_counter()
        while not stop.is_set() and time.perf_counter() - start < plan.drag_s:
            a = 2.0 * math.pi * (time.perf_counter() - start) / 4.0  # one turn in 4 s
            c = plan.center
            pos = (c[0], c[1] + plan.radius * math.cos(a), c[2] + plan.radius * math.sin(a))
            msg = _messages.TransformControlsUpdateMessage(
                name=plan.name, wxyz=plan.wxyz, position=pos
            )
            await ws.send(_encode(msg))
            await asyncio.sleep(dt)
        await ws.send(_encode(_messages.TransformControlsDragEndMessage(name=plan.name)))


async def _one_client(
    url: str, stop: asyncio.Event, stats: ClientStats, plan: ClientPlan = ClientPlan()
) -> None:
    t0 = time.perf_counter()
    drag: asyncio.Task | None = None
    try:
        async with connect(
            url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30
        ) as ws:
            await ws.send(_encode(_CAMERA))
            if plan.drag is not None:
                drag = asyncio.create_task(_drag_loop(ws, plan.drag, stop, t0))
            while not stop.is_set():
                if plan.stall is not None:
                    every, length = plan.stall
                    stats.stalled = (time.perf_counter() - t0) % every > every - length
                    if stats.stalled:
                        await asyncio.sleep(0.05)  # a stalled tab: nothing read
                        continue
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.25)
                except TimeoutError:
                    continue
                if stats.first_frame_s is None:
                    stats.first_frame_s = time.perf_counter() - t0
                stats.frames += 1
                stats.bytes += len(msg)
            if drag is not None:
                await drag
    except Exception as e:  # reported to the caller, never swallowed
        stats.errors.append(repr(e))


class HeadlessClients:
    """`n` websocket clients on a background event loop; `close()` disconnects them all."""

    def __init__(
        self,
        port: int,
        n: int,
        host: str = "127.0.0.1",
        plans: list[ClientPlan] | None = None,
    ) -> None:
        """`plans[i]` is what client i does (default: watch only)."""
        self.url = f"ws://{host}:{port}"
        self.stats = [ClientStats() for _ in range(n)]
        self.plans = list(plans or []) + [ClientPlan()] * (n - len(plans or []))
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="headless-clients", daemon=True)
        self._thread.start()
        self._ready.wait()

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stop = asyncio.Event()
            self._ready.set()
            await asyncio.gather(
                *(
                    _one_client(self.url, self._stop, s, p)
                    for s, p in zip(self.stats, self.plans, strict=True)
                )
            )

        self._loop.run_until_complete(main())

    def wait_first_frames(self, timeout_s: float = 30.0) -> bool:
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            if all(s.first_frame_s is not None or s.errors for s in self.stats):
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)
