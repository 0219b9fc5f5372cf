"""The websocket Origin check over real handshakes: a page from another site (or a DNS-rebinding
name) is refused before viser builds anything for it; this server's own pages, non-browser
clients and origins named with `--allow-origin` are accepted."""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import msgspec
import pytest
import viser
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from app.classroom.origin import OriginCheck, normalise_origin, origin_allowed
from tests.support.wire_client import CAMERA, wait_for


def handshake(port: int, origin: str | None, host: str | None = None) -> str:
    """'open' if the server kept the connection and sent the scene, else how it ended.
    `host` fakes the Host header (as a DNS-rebinding page would send its own name)."""
    sock = socket.create_connection(("127.0.0.1", port))
    uri = f"ws://{host or f'127.0.0.1:{port}'}"
    try:
        ws = connect(
            uri,
            sock=sock,
            origin=origin,  # type: ignore[arg-type]
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            open_timeout=10,
        )
    except InvalidStatus as e:
        return f"rejected {e.response.status_code}"
    try:
        ws.send(msgspec.msgpack.encode(CAMERA))
        ws.recv(timeout=10)
        ws.recv(timeout=2)  # a refused connection is closed right after the handshake
        return "open"
    except TimeoutError:
        return "open"
    except ConnectionClosed as e:
        return f"closed {e.rcvd.code if e.rcvd else None}"
    finally:
        ws.close()


def test_only_this_servers_pages_may_connect(server: viser.ViserServer) -> None:
    port = server.get_port()
    assert handshake(port, "http://evil.example") == "open"  # the control: viser accepts it
    check = OriginCheck.install(server, bind_host="127.0.0.1")
    connected: list[int] = []
    server.on_client_connect(lambda c: connected.append(c.client_id))
    assert handshake(port, None) == "open"  # not a browser (scripts, headless tests)
    assert handshake(port, f"http://127.0.0.1:{port}") == "open"  # a page it served
    assert handshake(port, f"http://localhost:{port}", host=f"localhost:{port}") == "open"
    n = len(connected)
    for origin, host in (
        ("http://evil.example", None),  # another site, in the local user's browser
        (f"http://127.0.0.1:{port + 1}", None),  # another local port
        ("null", None),  # a sandboxed frame or a file:// page
        (f"http://evil.example:{port}", f"evil.example:{port}"),  # DNS rebinding
    ):
        assert handshake(port, origin, host) == "closed 1008", origin
    assert check.refused == 4
    wait_for(lambda: not server._websock_server._live_connections, "the connections to go")
    assert len(connected) == n  # viser never built a client for a refused one
    assert server._websock_server._client_state_from_id == {}


def test_allow_origin_widens(server: viser.ViserServer) -> None:
    check = OriginCheck.install(
        server, bind_host="127.0.0.1", allow=("https://Notebook.example:8888/",)
    )
    port = server.get_port()
    assert handshake(port, "https://notebook.example:8888") == "open"
    assert handshake(port, "https://notebook.example:8889") == "closed 1008"
    assert check.refused == 1


def test_the_rule() -> None:
    allowed: frozenset[str] = frozenset()
    assert origin_allowed("http://10.0.0.5:8080", "10.0.0.5:8080", False, allowed)
    assert origin_allowed("HTTP://10.0.0.5:80", "10.0.0.5", False, allowed)  # default port
    assert not origin_allowed("http://10.0.0.5:8080", "10.0.0.6:8080", False, allowed)
    # bound to loopback, only loopback names: a rebinding page has its own name in both
    assert origin_allowed("http://[::1]:8080", "[::1]:8080", True, allowed)
    assert not origin_allowed("http://evil.example:8080", "evil.example:8080", True, allowed)
    assert origin_allowed("http://evil.example:8080", "evil.example:8080", False, allowed)
    assert not origin_allowed("http://x", None, False, allowed)
    assert origin_allowed("http://anything", "h", False, frozenset({"*"}))
    assert normalise_origin("HTTPS://Example.org:443/") == "https://example.org"
    for bad in ("example.org", "ftp://x", "http://x/path", ""):
        with pytest.raises(ValueError):
            normalise_origin(bad)


def test_serve_refuses_a_foreign_page_and_allow_origin_widens(tmp_path: Path) -> None:
    from app.ui.playground import Playground, ServeConfig

    app = Playground(
        ServeConfig(port=0, data_dir=tmp_path / "data", allow_origins=("http://lab.example",))
    )
    app.start()
    try:
        # open access on loopback: such a page would have had every right
        assert app.access.open_access
        assert handshake(app.port, "http://evil.example") == "closed 1008"
        assert handshake(app.port, "http://lab.example") == "open"
        assert handshake(app.port, f"http://127.0.0.1:{app.port}") == "open"
        assert app.origin.refused == 1
        assert app.sim.is_alive()
    finally:
        app.stop()


def test_the_cli_checks_allow_origin(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main

    assert main(["serve", "--port", "0", "--allow-origin", "example.org"]) == 2
    err = capsys.readouterr().err
    assert "--allow-origin" in err and "scheme://host" in err


def test_undecodable_frames_do_not_fill_the_log(
    server: viser.ViserServer, caplog: pytest.LogCaptureFixture
) -> None:
    """Each undecodable frame ends its sender's connection; the log gets one line, not a
    traceback per reconnect."""
    OriginCheck.install(server, bind_host="127.0.0.1")
    port = server.get_port()
    caplog.set_level(logging.WARNING, logger="websockets.server")
    for _ in range(5):
        ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        )
        ws.send(b"\x00\xffnot msgpack")
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=10)
    records = [r for r in caplog.records if r.name == "websockets.server"]
    assert len(records) <= 1 and all(r.exc_info is None for r in records), records
    assert "cannot decode" in caplog.text and "Traceback" not in caplog.text
    assert handshake(port, None) == "open"  # the server serves on
