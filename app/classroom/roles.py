"""Who may do what: spectators watch, one driver at a time drives, a teacher is in charge.

Pure logic, no viser: clients are integer ids. Rights:
- spectator (default): watch only;
- driver: instructions, teleop, recording; one at a time, released after `idle_timeout_s`
  without a driving action, on disconnect, or by hand-over;
- teacher: everything, including taking control, ending a turn, finetunes, deleting datasets
  and resetting the scene; unlocked by the passcode given at server start.
On a loopback bind with no passcode, everyone (the single local user) is a teacher. Wrong
passcodes are refused and slowed down: an exponential back-off per remote address (2, 4, 8 ...
s, so reconnecting does not reset it), and a global budget of wrong tries per minute from all
addresses together. Per-browser state (instruction rate, address) goes on disconnect; the
back-off stays with the address. `on_seat_change(fn)` hears every change of driver, including
an idle seat expiring. Times are seconds (monotonic clock).
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from app.limits import (
    GENERATED_PASSCODE_CHARS,
    INSTRUCTION_MAX_CHARS,
    INSTRUCTIONS_PER_MINUTE,
    PASSCODE_ALPHABET,
    PASSCODE_BACKOFF_MAX_S,
    PASSCODE_GLOBAL_FAILURES_PER_MINUTE,
    PASSCODE_MAX_CHARS,
    PASSCODE_MIN_CHARS,
)

log = logging.getLogger(__name__)


class Role(Enum):
    SPECTATOR = "spectator"
    DRIVER = "driver"
    TEACHER = "teacher"


class Right(Enum):
    DRIVE = "drive"  # instructions, teleop, recording
    TEACH = "teach"  # take control, end a turn, finetune, delete datasets, reset


class NotAllowed(PermissionError):
    """The client lacks a right; the message says what to do about it."""


@dataclass(frozen=True)
class AccessConfig:
    passcode: str | None  # None: no teacher passcode (only allowed on loopback)
    loopback: bool  # the server is bound to a loopback address
    idle_timeout_s: float = 120.0
    max_instruction_chars: int = INSTRUCTION_MAX_CHARS
    instructions_per_minute: int = INSTRUCTIONS_PER_MINUTE
    backoff_max_s: float = PASSCODE_BACKOFF_MAX_S
    global_failures_per_minute: int = PASSCODE_GLOBAL_FAILURES_PER_MINUTE

    def __post_init__(self) -> None:
        if not self.loopback and not self.passcode:
            raise ValueError("serving beyond loopback needs a teacher passcode")
        if self.passcode is not None and len(self.passcode) < PASSCODE_MIN_CHARS:
            raise ValueError(f"a teacher passcode needs at least {PASSCODE_MIN_CHARS} characters")


def generate_passcode() -> str:
    """A passcode to read aloud to a class: `GENERATED_PASSCODE_CHARS` (10) characters of an
    alphabet without look-alikes (no 0/O, 1/I/L), about 50 bits."""
    return "".join(secrets.choice(PASSCODE_ALPHABET) for _ in range(GENERATED_PASSCODE_CHARS))


class AccessControl:
    """Roles of connected clients and the one driving seat. Thread-safe."""

    def __init__(self, config: AccessConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._lock = threading.Lock()
        self._teachers: set[int] = set()
        self._clients: set[int] = set()
        self._driver: int | None = None
        self._last_drive = 0.0
        self._address: dict[int, str] = {}  # client -> remote address
        self._failures: dict[str, int] = {}  # address -> wrong passcodes in a row
        self._locked_until: dict[str, float] = {}  # address -> no tries before this
        self._global_failures: deque[float] = deque()  # when, from any address
        self.wrong_passcodes = 0  # wrong tries counted (not those refused while locked out)
        self._instructions: dict[int, deque[float]] = {}
        self._seat_listeners: list[Callable[[int | None, int | None], None]] = []

    @property
    def open_access(self) -> bool:
        """Loopback without a passcode: the single local user has every right."""
        return self.config.loopback and not self.config.passcode

    # ---- clients ------------------------------------------------------------------------------
    def connect(self, client: int, address: str | None = None) -> None:
        """A browser connected from `address` (its remote IP: the key of the passcode
        back-off; None: its own id is the key)."""
        with self._lock:
            self._clients.add(client)
            self._address[client] = address or f"client {client}"

    def disconnect(self, client: int) -> None:
        """A browser left: its seat, role and counters go (the back-off stays with its
        address)."""
        with self._seat_change():
            self._clients.discard(client)
            self._teachers.discard(client)
            self._address.pop(client, None)
            self._instructions.pop(client, None)
            if self._driver == client:
                self._driver = None

    def tracked_clients(self) -> set[int]:
        """Every client id some per-client state is kept for (for leak checks)."""
        with self._lock:
            return self._clients | self._teachers | set(self._address) | set(self._instructions)

    def on_seat_change(self, fn: Callable[[int | None, int | None], None]) -> None:
        """`fn(old_driver, new_driver)` after every change of the seat, on the thread that
        made it (keep it short; it must not call back into this object's locks' holders)."""
        self._seat_listeners.append(fn)

    def _seat_change(self) -> _SeatChange:
        return _SeatChange(self)

    def role(self, client: int) -> Role:
        with self._lock:
            return self._role(client)

    def _role(self, client: int) -> Role:
        if self.open_access or client in self._teachers:
            return Role.TEACHER
        if client == self._driver:
            return Role.DRIVER
        return Role.SPECTATOR

    @property
    def driver(self) -> int | None:
        with self._seat_change():
            self._expire_idle()
            return self._driver

    # ---- rights -------------------------------------------------------------------------------
    def require(self, client: int | None, right: Right) -> None:
        """Raise `NotAllowed` unless `client` has `right` now; a driving action refreshes the
        idle timer. `client=None` means the server itself (always allowed)."""
        if client is None:
            return
        with self._seat_change():
            self._expire_idle()
            role = self._role(client)
            if right is Right.TEACH and role is not Role.TEACHER:
                raise NotAllowed("Only the teacher can do that.")
            if right is Right.DRIVE:
                if role is Role.SPECTATOR:
                    who = "nobody" if self._driver is None else f"browser {self._driver}"
                    raise NotAllowed(
                        f"You are watching; {who} is driving. Press 'Request control' first."
                    )
                if self._driver == client:
                    self._last_drive = self._clock()  # driving keeps the seat

    def check_instruction(self, client: int | None, text: str) -> None:
        """Length and rate limits per client (raises `NotAllowed` / `ValueError`)."""
        if len(text) > self.config.max_instruction_chars:
            raise ValueError(
                f"That instruction has {len(text)} characters; the limit is "
                f"{self.config.max_instruction_chars}."
            )
        if client is None:
            return
        now = self._clock()
        with self._lock:
            q = self._instructions.setdefault(client, deque())
            while q and now - q[0] > 60.0:
                q.popleft()
            if len(q) >= self.config.instructions_per_minute:
                raise NotAllowed(
                    f"At most {self.config.instructions_per_minute} instructions a minute; "
                    f"wait {60.0 - (now - q[0]):.0f} s."
                )
            q.append(now)

    # ---- the driving seat ---------------------------------------------------------------------
    def request_control(self, client: int) -> bool:
        """Take the free seat (True) or learn it is taken (False). Teachers always get it."""
        with self._seat_change():
            self._expire_idle()
            if self._driver is None or self._driver == client or self._role(client) is Role.TEACHER:
                self._driver = client
                self._last_drive = self._clock()
                return True
            return False

    def release(self, client: int) -> None:
        with self._seat_change():
            if self._driver == client:
                self._driver = None

    def hand_over(self, client: int, to: int) -> None:
        with self._seat_change():
            if self._driver != client and self._role(client) is not Role.TEACHER:
                raise NotAllowed("Only the driver (or the teacher) can hand over control.")
            if to not in self._clients:
                raise ValueError(f"browser {to} is not connected")
            self._driver = to
            self._last_drive = self._clock()

    def end_turn(self, client: int) -> None:
        """The teacher ends whoever's turn it is."""
        with self._seat_change():
            if self._role(client) is not Role.TEACHER:
                raise NotAllowed("Only the teacher can end a driver's turn.")
            self._driver = None

    def _expire_idle(self) -> None:
        if (
            self._driver is not None
            and self._clock() - self._last_drive > self.config.idle_timeout_s
        ):
            self._driver = None

    # ---- teacher passcode ---------------------------------------------------------------------
    def unlock_teacher(self, client: int, passcode: str) -> bool:
        """True if `passcode` is right. A wrong try locks the client's address out for 2^n
        seconds (n wrong tries in a row from it, at most `backoff_max_s`); past
        `global_failures_per_minute` wrong tries from all addresses, everyone waits."""
        now = self._clock()
        with self._lock:
            address = self._address.get(client, f"client {client}")
            until = self._locked_until.get(address, 0.0)
            if now < until:
                raise NotAllowed(f"Too many wrong passcodes; try again in {until - now:.0f} s.")
            g = self._global_failures
            while g and now - g[0] > 60.0:
                g.popleft()
            if len(g) >= self.config.global_failures_per_minute:
                raise NotAllowed(
                    "Too many wrong passcodes on this server; try again in "
                    f"{60.0 - (now - g[0]):.0f} s."
                )
            expected = self.config.passcode
            typed = passcode if isinstance(passcode, str) else ""
            if (
                expected
                and len(typed) <= PASSCODE_MAX_CHARS
                and hmac.compare_digest(typed.encode(), expected.encode())
            ):
                self._teachers.add(client)
                self._failures.pop(address, None)
                return True
            n = self._failures.get(address, 0) + 1
            self._failures[address] = n
            self._locked_until[address] = now + min(2.0**n, self.config.backoff_max_s)
            g.append(now)
            self.wrong_passcodes += 1
            if len(self._failures) > 10_000:  # forget addresses whose lock ended long ago
                old = [a for a, t in self._locked_until.items() if now - t > 3600.0]
                for a in old:
                    self._failures.pop(a, None)
                    self._locked_until.pop(a, None)
            log.warning("wrong teacher passcode from %s (%d in a row)", address, n)
            return False


class _SeatChange:
    """`with access._seat_change():` holds the lock and, after releasing it, tells the seat
    listeners if the driver changed inside the block."""

    def __init__(self, access: AccessControl) -> None:
        self.access = access

    def __enter__(self) -> None:
        self.access._lock.acquire()
        self.before = self.access._driver

    def __exit__(self, *exc: object) -> None:
        after = self.access._driver
        self.access._lock.release()
        if after != self.before:
            for fn in list(self.access._seat_listeners):
                try:
                    fn(self.before, after)
                except Exception:
                    log.exception("seat listener failed")
