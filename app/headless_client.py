"""Headless browsers for tests and benchmarks: websocket clients that speak viser's protocol.

Each client connects the way the stock Viser client does (subprotocol `viser-v<version>`),
receives the scene and every update, and counts frames and bytes. It sends nothing, so it
behaves like a spectator tab that renders instantly.
"""

from __future__ import annotations

import asyncio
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
    errors: list[str] = field(default_factory=list)


async def _one_client(url: str, stop: asyncio.Event, stats: ClientStats) -> None:
    t0 = time.perf_counter()
    try:
        async with connect(
            url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30
        ) as ws:
            await ws.send(msgspec.msgpack.encode(_CAMERA.as_serializable_dict()))
            while not stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.25)
                except TimeoutError:
                    continue
                if stats.first_frame_s is None:
                    stats.first_frame_s = time.perf_counter() - t0
                stats.frames += 1
                stats.bytes += len(msg)
    except Exception as e:  # reported to the caller, never swallowed
        stats.errors.append(repr(e))


class HeadlessClients:
    """`n` websocket clients on a background event loop; `close()` disconnects them all."""

    def __init__(self, port: int, n: int, host: str = "127.0.0.1") -> None:
        self.url = f"ws://{host}:{port}"
        self.stats = [ClientStats() for _ in range(n)]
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
            await asyncio.gather(*(_one_client(self.url, self._stop, s) for s in self.stats))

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
