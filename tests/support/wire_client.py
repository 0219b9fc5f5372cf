"""A raw viser websocket client for tests that must send what no stock client would.

`WireClient` connects as the stock client does (subprotocol `viser-v<version>`, msgpack
dicts, the camera message first) and can then send anything: any property on any input, NaN,
unknown message types, garbage bytes. A reader thread keeps every message the server sends
(decoded), so a test can check what a browser would have been shown.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import viser
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

TIMEOUT_S = 5.0  # [s] for anything to arrive

CAMERA = {  # what a browser tab sends first; viser then counts it as a connected client
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [0.7, -0.5, 0.4],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}


def decode(frame: bytes) -> list[dict]:
    """viser's outgoing frame: [8 B raw size][8 B zstd size][zstd msgpack {messages: [...]}]."""
    raw, packed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + packed], max_output_size=raw)
    return msgspec.msgpack.decode(inner)["messages"]


def strings(obj: Any) -> Iterator[str]:
    """Every str inside a decoded message (dict keys and values, lists, nested)."""
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from strings(k)
            yield from strings(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from strings(v)


class WireClient:
    """A websocket client that speaks viser's wire format directly (see the module doc)."""

    def __init__(self, port: int, origin: str | None = None, keep: bool = True) -> None:
        """`origin`: the Origin header to send (None: none, as a non-browser client);
        `keep`: store what the server sends (False: only count frames)."""
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=30,
            origin=origin,  # type: ignore[arg-type]
        )
        self.keep = keep
        self.received: list[dict] = []
        self.frames = 0
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(CAMERA)

    def _read(self) -> None:
        try:
            for frame in self.ws:
                assert isinstance(frame, bytes)
                messages = decode(frame) if self.keep else []
                with self._lock:
                    self.frames += 1
                    self.received.extend(messages)
        except ConnectionClosed:
            pass
        finally:
            self.closed.set()

    def send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def send_raw(self, data: bytes) -> None:
        self.ws.send(data)

    def gui(self, uuid: str, /, **updates: Any) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})

    def gizmo(self, kind: str, name: str, /, **fields: Any) -> None:
        self.send({"type": f"TransformControls{kind}Message", "name": name, "owner": "", **fields})

    def messages(self) -> list[dict]:
        with self._lock:
            return list(self.received)

    def values_for(self, uuid: str) -> list[Any]:
        """Every `value` the server sent this client for input `uuid`, in order."""
        return [
            m["updates"]["value"]
            for m in self.messages()
            if m.get("type") == "GuiUpdateMessage"
            and m.get("uuid") == uuid
            and "value" in m["updates"]
        ]

    def close(self) -> None:
        self.ws.close()
        self._reader.join(timeout=2.0)


def wait_for(pred: Callable[[], Any], what: str, timeout_s: float = TIMEOUT_S) -> Any:
    """Poll `pred()` until truthy (returned) or fail saying `what` did not happen."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
