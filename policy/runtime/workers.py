"""Inference workers: where `Policy.infer` runs for the `AsyncController`
(`policy.runtime.controller`).

- `InlineWorker` (headless eval): computes at once, but the result becomes visible only
  `ceil(latency_s * fps)` control ticks later, so results depend on sim time, not wall clock.
- `ThreadWorker` (live app): one background thread; results land in a thread-safe inbox.

Both turn an exception in `infer` (NaN actions included: `ActionChunk` refuses them) into an
error `InferenceResult` carrying the traceback; neither dies of it.

A request also carries the queued actions the robot will execute before its answer can arrive
(`InferenceRequest.queued`, the committed prefix): the chunk should continue them rather than
restart from the observation, which is stale by then. A policy that can use them implements
`ContinuingPolicy` (`infer_after(obs, queued)`, as real-time chunking conditions on the
committed prefix); any other policy gets `infer(obs)` and the queue merges its chunk by
timestep as usual.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from policy.runtime.limits import delay_ticks
from policy.types import ActionChunk, Observation, Policy
from scenes.tabletop import CONTROL_HZ

log = logging.getLogger(__name__)

#: Worker-thread hook run before `infer`: (observation, request context) -> observation,
#: e.g. rendering the cameras from a `SimSnapshot` off the control thread.
Prepare = Callable[[Observation, Any], Observation]


@dataclass(frozen=True)
class InferenceRequest:
    """One observation to infer from, tagged so that a late answer can be recognised."""

    request_id: int
    tick: int  # control tick it was made at
    obs: Observation
    context: Any = None  # opaque, for the worker's `prepare` hook (e.g. a SimSnapshot)
    #: (n, 6) SO-100 units: the queued actions for timesteps `obs.timestep .. obs.timestep +
    #: n - 1`, the ones the robot will execute while the chunk is computed.
    queued: np.ndarray | None = None


@runtime_checkable
class ContinuingPolicy(Protocol):
    """A policy that can continue the queued actions instead of restarting from `obs`."""

    def infer_after(self, obs: Observation, queued: np.ndarray) -> ActionChunk:
        """A chunk from `obs.timestep` on whose first `len(queued)` actions are `queued`
        (n, 6) SO-100 units, or that disagrees with them only where `obs` says it must."""
        ...


@dataclass(frozen=True)
class InferenceResult:
    """The answer to request `request_id`: a chunk, or the error that replaced it."""

    request_id: int
    chunk: ActionChunk | None
    error: str | None  # one line, then the traceback
    latency_s: float  # [s] request to availability (sim time inline, wall time threaded)

    def __post_init__(self) -> None:
        if (self.chunk is None) == (self.error is None):
            raise ValueError("an InferenceResult holds exactly one of chunk and error")
        if not self.latency_s >= 0.0:
            raise ValueError(f"latency_s must be >= 0 [s], got {self.latency_s}")


class InferenceWorker(Protocol):
    """What the controller needs from a worker. `poll` returns the results ready at `tick`."""

    def submit(self, request: InferenceRequest) -> None: ...

    def poll(self, tick: int) -> list[InferenceResult]: ...


def _infer(
    policy: Policy, prepare: Prepare | None, request: InferenceRequest
) -> tuple[ActionChunk | None, str | None]:
    """Run the policy on one request; an exception becomes an error string (and a log line)."""
    try:
        obs = request.obs if prepare is None else prepare(request.obs, request.context)
        queued = request.queued
        if queued is not None and len(queued) and isinstance(policy, ContinuingPolicy):
            chunk = policy.infer_after(obs, queued)
        else:
            chunk = policy.infer(obs)
        if not isinstance(chunk, ActionChunk):
            raise TypeError(f"{policy.name}.infer returned {type(chunk).__name__}, not ActionChunk")
        return chunk, None
    except Exception as e:
        log.exception("policy %s failed on request %d", policy.name, request.request_id)
        return None, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"


class InlineWorker:
    """Step-locked latency: `submit` computes now; `poll(tick)` releases a result once
    `tick >= request.tick + ceil(latency_s * fps)`."""

    def __init__(
        self,
        policy: Policy,
        latency_s: float = 0.0,
        fps: float = CONTROL_HZ,
        prepare: Prepare | None = None,
    ) -> None:
        self.policy = policy
        self.delay_ticks = delay_ticks(latency_s, fps)
        self._latency_s = self.delay_ticks / fps  # [s] of sim time
        self._prepare = prepare
        self._pending: list[tuple[int, InferenceResult]] = []  # (ready tick, result)

    def submit(self, request: InferenceRequest) -> None:
        chunk, error = _infer(self.policy, self._prepare, request)
        ready = request.tick + self.delay_ticks
        result = InferenceResult(request.request_id, chunk, error, self._latency_s)
        self._pending.append((ready, result))

    def poll(self, tick: int) -> list[InferenceResult]:
        ready = [r for t, r in self._pending if t <= tick]
        self._pending = [(t, r) for t, r in self._pending if t > tick]
        return ready


class ThreadWorker:
    """One daemon thread running `policy.infer`. A request submitted while one computes waits
    in a one-slot mailbox (a newer one replaces it). Use as a context manager or `close()`."""

    def __init__(self, policy: Policy, prepare: Prepare | None = None, name: str = "") -> None:
        self.policy = policy
        self._prepare = prepare
        self._cv = threading.Condition()
        self._next: tuple[InferenceRequest, float] | None = None  # (request, submit time [s])
        self._inbox: list[InferenceResult] = []
        self._closed = False
        self._busy = False
        self._thread = threading.Thread(
            target=self._run, name=name or f"infer-{policy.name}", daemon=True
        )
        self._thread.start()

    def submit(self, request: InferenceRequest) -> None:
        with self._cv:
            if self._closed:
                raise RuntimeError("ThreadWorker is closed")
            if self._next is not None:
                log.debug("request %d replaced before it started", self._next[0].request_id)
            self._next = (request, time.perf_counter())
            self._cv.notify_all()

    def poll(self, tick: int) -> list[InferenceResult]:
        """The results that arrived since the last poll; raises if the thread has died."""
        with self._cv:
            out, self._inbox = self._inbox, []
            if not out and not self._closed and not self._thread.is_alive():
                raise RuntimeError(f"inference thread {self._thread.name} died")
        return out

    @property
    def busy(self) -> bool:
        """A request is computing or waiting."""
        with self._cv:
            return self._busy or self._next is not None

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until nothing computes or waits (tests, shutdown) [s]; False on timeout."""
        deadline = time.perf_counter() + timeout_s
        with self._cv:
            while self._busy or self._next is not None:
                left = deadline - time.perf_counter()
                if left <= 0 or not self._cv.wait(left):
                    return not (self._busy or self._next is not None)
        return True

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the thread after the call in progress (waits up to `timeout_s` [s])."""
        with self._cv:
            self._closed = True
            self._next = None
            self._cv.notify_all()
        self._thread.join(timeout_s)

    def __enter__(self) -> ThreadWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        try:
            self._serve()
        finally:  # a prepare hook's GL context must be freed on the thread that made it
            close = getattr(self._prepare, "close", None)
            if callable(close):
                close()

    def _serve(self) -> None:
        while True:
            with self._cv:
                while self._next is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                assert self._next is not None
                request, t_submit = self._next
                self._next = None
                self._busy = True
            chunk, error = _infer(self.policy, self._prepare, request)
            latency = max(0.0, time.perf_counter() - t_submit)
            with self._cv:
                self._inbox.append(InferenceResult(request.request_id, chunk, error, latency))
                self._busy = False
                self._cv.notify_all()


__all__ = [
    "ContinuingPolicy",
    "InferenceRequest",
    "InferenceResult",
    "InferenceWorker",
    "InlineWorker",
    "Prepare",
    "ThreadWorker",
]
