"""Who may do what: spectators watch, one driver at a time drives, a teacher is in charge.

Pure logic, no viser: clients are integer ids. Rights:
- spectator (default): watch only;
- driver: instructions, teleop, recording; one at a time, released after `idle_timeout_s`
  without a driving action, on disconnect, or by hand-over;
- teacher: everything, including taking control, ending a turn, finetunes, deleting datasets
  and resetting the scene; unlocked by the passcode given at server start.
On a loopback bind with no passcode, everyone (the single local user) is a teacher. Wrong
passcodes are refused and slowed down (exponential back-off per client). Times are seconds
(monotonic clock).
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from app.limits import INSTRUCTION_MAX_CHARS, INSTRUCTIONS_PER_MINUTE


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

    def __post_init__(self) -> None:
        if not self.loopback and not self.passcode:
            raise ValueError("serving beyond loopback needs a teacher passcode")
        if self.passcode is not None and len(self.passcode) < 4:
            raise ValueError("a teacher passcode needs at least 4 characters")


def generate_passcode() -> str:
    """A passcode that is easy to read aloud to a class (6 digits)."""
    return f"{secrets.randbelow(10**6):06d}"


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
        self._failures: dict[int, int] = {}
        self._locked_until: dict[int, float] = {}
        self._instructions: dict[int, deque[float]] = {}

    @property
    def open_access(self) -> bool:
        """Loopback without a passcode: the single local user has every right."""
        return self.config.loopback and not self.config.passcode

    # ---- clients ------------------------------------------------------------------------------
    def connect(self, client: int) -> None:
        with self._lock:
            self._clients.add(client)

    def disconnect(self, client: int) -> None:
        with self._lock:
            self._clients.discard(client)
            self._teachers.discard(client)
            if self._driver == client:
                self._driver = None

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
        with self._lock:
            self._expire_idle()
            return self._driver

    # ---- rights -------------------------------------------------------------------------------
    def require(self, client: int | None, right: Right) -> None:
        """Raise `NotAllowed` unless `client` has `right` now; a driving action refreshes the
        idle timer. `client=None` means the server itself (always allowed)."""
        if client is None:
            return
        with self._lock:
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
        with self._lock:
            self._expire_idle()
            if self._driver is None or self._driver == client or self._role(client) is Role.TEACHER:
                self._driver = client
                self._last_drive = self._clock()
                return True
            return False

    def release(self, client: int) -> None:
        with self._lock:
            if self._driver == client:
                self._driver = None

    def hand_over(self, client: int, to: int) -> None:
        with self._lock:
            if self._driver != client and self._role(client) is not Role.TEACHER:
                raise NotAllowed("Only the driver (or the teacher) can hand over control.")
            if to not in self._clients:
                raise ValueError(f"browser {to} is not connected")
            self._driver = to
            self._last_drive = self._clock()

    def end_turn(self, client: int) -> None:
        """The teacher ends whoever's turn it is."""
        with self._lock:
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
        """True if `passcode` is right. Wrong tries lock the client out for 2^n seconds."""
        now = self._clock()
        with self._lock:
            until = self._locked_until.get(client, 0.0)
            if now < until:
                raise NotAllowed(f"Too many wrong passcodes; try again in {until - now:.0f} s.")
            expected = self.config.passcode
            if expected and hmac.compare_digest(passcode.encode(), expected.encode()):
                self._teachers.add(client)
                self._failures.pop(client, None)
                return True
            n = self._failures.get(client, 0) + 1
            self._failures[client] = n
            self._locked_until[client] = now + min(2.0**n, 300.0)
            return False
