"""`OriginCheck`: the websocket accepts pages of this server only (and origins named with
`serve --allow-origin`), and says which address each browser connects from.

A web page on another site can open a websocket to `ws://localhost:8080` from the local user's
browser; the browser then sends that site's `Origin`. With open access (loopback, no passcode)
such a page would have every right, so a connection is refused unless:
- it has no `Origin` header (not a browser: headless clients, scripts, tests), or
- its `Origin` is one of the allowed origins (exact `scheme://host[:port]`, or `*`), or
- its `Origin` names the host the browser connected to (the `Host` header: a page this server
  served), and, on a loopback bind, that host is a loopback name (`localhost`, `127.x.x.x`,
  `[::1]`): a DNS-rebinding page has its own name in both headers, not a loopback one.

How it hooks viser (1.1.1, pinned by `app.classroom.viser_pin`): a coroutine put first in the
websocket server's connect callbacks. viser's `ws_handler` has stored the raw websockets
connection (`_live_connections[client_id]`, with the handshake's `request.headers`) but built
no `ClientHandle`, run none of our callbacks and read no message. A refused connection is
closed (1008), its two entries are removed, and the callback raises `OriginRefused`, which ends
viser's handler before anything else runs; the websockets library's traceback log line for that
exception is filtered out (`refused` counts them), and so are the tracebacks of frames viser
cannot decode (one line per `UNDECODABLE_LOG_S` instead).
"""

from __future__ import annotations

import ipaddress
import logging
import time
from typing import Any, Final
from urllib.parse import urlsplit

import viser

from app.classroom.viser_pin import check_pins
from policy.net import is_loopback

log = logging.getLogger(__name__)

CLOSE_POLICY_VIOLATION: Final = 1008  # websocket close code
UNDECODABLE_LOG_S: Final = 10.0  # [s] undecodable frames are logged at most this often
_DEFAULT_PORTS: Final = {"http": 80, "https": 443, "ws": 80, "wss": 443}


class OriginRefused(ConnectionRefusedError):
    """A websocket whose `Origin` this server does not accept (ends viser's handler)."""


def normalise_origin(origin: str) -> str:
    """`scheme://host[:port]` in lower case, without a default port or trailing slash; raises
    `ValueError` for anything else (e.g. a path, or no scheme)."""
    o = origin.strip().rstrip("/").lower()
    if o == "*":
        return o
    parts = urlsplit(o)
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path:
        raise ValueError(f"an origin is scheme://host[:port] (http or https), got {origin!r}")
    port = parts.port
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    keep = port is not None and port != _DEFAULT_PORTS[parts.scheme]
    return f"{parts.scheme}://{host}" + (f":{port}" if keep else "")


def _host_port(value: str, default_port: int) -> tuple[str, int] | None:
    parts = urlsplit(f"//{value.strip().lower()}")
    try:
        port = parts.port or default_port
    except ValueError:
        return None
    return (parts.hostname, port) if parts.hostname else None


def _loopback_name(host: str) -> bool:
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def origin_allowed(
    origin: str | None, host_header: str | None, loopback_bind: bool, allowed: frozenset[str]
) -> bool:
    """The rule of the module docstring for one handshake's `Origin` and `Host` headers."""
    if origin is None:
        return True
    try:
        o = normalise_origin(origin)
    except ValueError:
        return False  # "null" (sandboxed frames, file://), or garbage
    if "*" in allowed or o in allowed:
        return True
    if host_header is None:
        return False
    scheme = urlsplit(o).scheme
    ours = _host_port(host_header, _DEFAULT_PORTS[scheme])
    theirs = _host_port(o.split("://", 1)[1], _DEFAULT_PORTS[scheme])
    if ours is None or ours != theirs:
        return False
    return not loopback_bind or _loopback_name(ours[0])


class _QuietHandlerErrors(logging.Filter):
    """websockets logs 'connection handler failed' with a traceback whenever viser's handler
    ends with an exception: for our `OriginRefused` (dropped: counted in `refused`), and for
    every frame viser cannot decode (it then closes that connection). A hostile browser could
    fill the log with those tracebacks by reconnecting; they become one line per
    `UNDECODABLE_LOG_S`."""

    def __init__(self) -> None:
        super().__init__()
        self._last = -UNDECODABLE_LOG_S
        self.undecodable = 0

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, OriginRefused):
            return False
        if exc is None or not _from_deserialize(exc):
            return True
        self.undecodable += 1
        now = time.monotonic()
        if now - self._last < UNDECODABLE_LOG_S:
            return False
        self._last = now
        record.msg, record.args = (
            "a browser sent a frame viser cannot decode (%s); its connection was closed "
            "(%d so far)",
            (type(exc).__name__, self.undecodable),
        )
        record.exc_info, record.exc_text, record.levelno, record.levelname = (
            None,
            None,
            logging.WARNING,
            "WARNING",
        )
        return True


_LOG_FILTER: Final = _QuietHandlerErrors()  # one for the process: it is on a global logger


def _from_deserialize(exc: BaseException) -> bool:
    """True if `exc` was raised inside viser's `Message.deserialize` (a bad frame)."""
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "deserialize":
            return True
        tb = tb.tb_next
    return False


class OriginCheck:
    """Install with `OriginCheck.install(server, bind_host=..., allow=(...))` before browsers
    connect. `refused` counts refused handshakes; `address(client_id)` is a connected
    browser's remote IP address."""

    def __init__(self, server: viser.ViserServer, bind_host: str, allowed: frozenset[str]):
        self.server = server
        self.loopback_bind = is_loopback(bind_host)
        self.allowed = allowed
        self.refused = 0
        self._ws = server._websock_server
        self._logged: set[str] = set()
        self.log_filter = _LOG_FILTER

    @classmethod
    def install(
        cls, server: viser.ViserServer, *, bind_host: str, allow: tuple[str, ...] = ()
    ) -> OriginCheck:
        """Pin viser (`InboundPinError` if it differs), then check every new websocket."""
        check_pins(server)
        self = cls(server, bind_host, frozenset(normalise_origin(a) for a in allow))
        self._ws._client_connect_cb.insert(0, self._on_connect)
        logger = logging.getLogger("websockets.server")
        if self.log_filter not in logger.filters:
            logger.addFilter(self.log_filter)
        return self

    def address(self, client_id: int) -> str | None:
        """The remote IP address of a connected browser (None once it has gone)."""
        raw = self._ws._live_connections.get(client_id)
        addr = getattr(raw, "remote_address", None)
        return str(addr[0]) if addr else None

    async def _on_connect(self, conn: Any) -> None:
        cid = conn.client_id
        raw = self._ws._live_connections.get(cid)
        origin: str | None = "?"
        host: str | None = "?"
        try:
            headers = raw.request.headers  # type: ignore[union-attr]
            origins, hosts = headers.get_all("Origin"), headers.get_all("Host")
            if len(origins) > 1 or len(hosts) != 1:
                raise ValueError(f"{len(origins)} Origin and {len(hosts)} Host headers")
            origin, host = (origins[0] if origins else None), hosts[0]
            ok = origin_allowed(origin, host, self.loopback_bind, self.allowed)
        except Exception:  # malformed headers, or viser / websockets changed: fail closed
            log.warning("origin check: refusing client %s", cid, exc_info=True)
            ok = False
        if ok:
            return
        self.refused += 1
        key = str(origin)[:100]
        if key not in self._logged and len(self._logged) < 100:
            self._logged.add(key)
            log.warning("refused a websocket from origin %r (Host %r)", origin, host)
        self._ws._client_state_from_id.pop(cid, None)
        self._ws._live_connections.pop(cid, None)
        if raw is not None:
            await raw.close(CLOSE_POLICY_VIOLATION, "origin not allowed")
        raise OriginRefused(f"origin {origin!r} is not allowed")


__all__ = ["OriginCheck", "OriginRefused", "normalise_origin", "origin_allowed"]
