"""`smolvla-playground serve`: start the playground and print the URL actually served."""

from __future__ import annotations

import argparse
import errno
import logging
import signal
import socket
import sys
import time
from pathlib import Path

from app.classroom.gate import PASSCODE_FILE_ENV, resolve_passcode
from app.classroom.origin import normalise_origin
from app.errors import CliError
from app.limits import PASSCODE_MAX_CHARS, PASSCODE_MIN_CHARS
from app.runtime.policies import INFERENCE_HELP


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the browser playground (default: 127.0.0.1:8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--data-dir", type=Path, default=Path("data"), help="datasets, checkpoints")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    p.add_argument(
        "--policy", default="scripted", help="scripted (default) | tiny | checkpoint PATH | Hub id"
    )
    p.add_argument(
        "--policy-server", metavar="HOST:PORT", help="run --policy on lerobot's policy server"
    )
    p.add_argument(
        "--trust-policy-server",
        action="store_true",
        help="allow a non-loopback policy server (its pickles can run code here)",
    )
    p.add_argument("--inference", default="fast", metavar="NAME", help=INFERENCE_HELP)
    p.add_argument(
        "--teacher-passcode",
        metavar="CODE",
        help="unlocks the teacher role and turns on roles (also: env SMOLVLA_TEACHER_PASSCODE, "
        "or the first line of the file env SMOLVLA_TEACHER_PASSCODE_FILE names); generated and "
        "printed when serving beyond loopback without one",
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also accept browser pages from ORIGIN (scheme://host[:port], or *; repeatable); "
        "by default only pages this server served may open its websocket",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=120.0,
        metavar="SECONDS",
        help="free the driver's seat after this long without driving (default 120)",
    )
    p.set_defaults(func=run)


def _check_bindable(host: str, port: int) -> None:
    """Fail clearly if `host` cannot be bound at all; a busy port is handled by viser."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, 0))
        except OSError as e:
            raise CliError(f"cannot bind to {host}: {e.strerror}") from e
    if not 0 <= port <= 65535:
        raise CliError(f"--port must be 0..65535, got {port}")


def _port_busy(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            return e.errno == errno.EADDRINUSE
    return False


def _stop_on_signals() -> None:
    """Ctrl-C (SIGINT) and `kill` / `docker stop` (SIGTERM) both end `run` through its clean
    stop. SIGINT is reset to Python's handler because a launcher may have left it ignored (a
    background job of a non-interactive shell starts with SIGINT ignored, and Python keeps an
    ignored SIGINT), and SIGTERM would otherwise kill the process without `app.stop()`."""

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, stop)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    _check_bindable(args.host, args.port)
    busy = args.port != 0 and _port_busy(args.host, args.port)
    try:
        passcode, generated = resolve_passcode(args.host, args.teacher_passcode)
    except ValueError as e:
        raise CliError(str(e)) from None
    if passcode is not None and not PASSCODE_MIN_CHARS <= len(passcode) <= PASSCODE_MAX_CHARS:
        raise CliError(
            f"the teacher passcode (--teacher-passcode, SMOLVLA_TEACHER_PASSCODE or "
            f"{PASSCODE_FILE_ENV}) needs "
            f"{PASSCODE_MIN_CHARS} to {PASSCODE_MAX_CHARS} characters"
        )
    if not args.idle_timeout > 0:
        raise CliError(f"--idle-timeout must be > 0 seconds, got {args.idle_timeout}")
    try:
        origins = tuple(normalise_origin(o) for o in args.allow_origin)
    except ValueError as e:
        raise CliError(f"--allow-origin: {e}") from None
    from app.ui.playground import Playground, ServeConfig  # heavy imports after arg checks

    app = Playground(
        ServeConfig(
            host=args.host,
            port=args.port,
            data_dir=args.data_dir,
            seed=args.seed,
            policy=args.policy,
            policy_server=args.policy_server,
            trust_policy_server=args.trust_policy_server,
            inference=args.inference,
            teacher_passcode=passcode,
            idle_timeout_s=args.idle_timeout,
            allow_origins=origins,
        )
    )
    if busy and app.port != args.port:
        print(f"port {args.port} is busy; serving on port {app.port} instead", flush=True)
    _stop_on_signals()
    app.start()
    print(f"SmolVLA Playground at {app.url}  (Ctrl-C to stop)", flush=True)
    if generated:
        print(f"Teacher passcode: {passcode}  (serving beyond loopback needs one)", flush=True)
    elif passcode is not None:  # given by the user: never printed (it would reach the logs)
        print("Roles are on: browsers watch until they request control.", flush=True)
    try:
        while app.sim.is_alive():
            time.sleep(0.5)
        print("the simulation thread stopped; see the log above", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        app.stop()
