"""`AsyncController`: the robot side of asynchronous inference, one decision per control tick.

Shared by the live app (with a `ThreadWorker`) and headless eval (with an `InlineWorker`).
Each `step`: merge the chunks that arrived, request a new chunk from the newest observation
when `queue / H <= g` and none is in flight, pop the next action (None: hold position).
A request carries the committed actions too: the queued ones that will execute before its
answer can arrive (as many as the last answer took ticks, as real-time chunking's inference
delay). A policy that implements `policy.runtime.workers.ContinuingPolicy` continues them instead of
restarting from the observation, which is stale by the time its chunk executes.

Timesteps in the queue are *action steps*: the index of the action within the run of the
current instruction, advanced only when an action executes. The policy still sees control
ticks (`Observation.timestep`); the controller rebases each chunk onto the action step the
request was made at. So while the arm holds nothing goes stale, and g = 0 is synchronous
(wait for the chunk, execute all H of it), as in lerobot's client.

Thread-safety: `step` belongs to the control thread; `start`, `stop`, `set_threshold`,
`set_aggregate` and `status` may be called from any thread.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from policy.runtime.queue import AGGREGATE_FUNCTIONS, ActionQueue, get_aggregate
from policy.runtime.workers import (
    InferenceRequest,
    InferenceResult,
    InferenceWorker,
    InlineWorker,
    ThreadWorker,
)
from policy.types import Observation

log = logging.getLogger(__name__)

State = Literal["idle", "running", "done", "error"]
LATENCY_WINDOW = 1000  # chunks: latency statistics cover the most recent ones


@dataclass(frozen=True)
class AsyncConfig:
    """How the controller schedules and merges chunks."""

    threshold: float = 0.7  # g: request when queue / H <= g; 0 = synchronous
    aggregate: str = "weighted_average"  # a name in policy.runtime.queue.AGGREGATE_FUNCTIONS

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold g must be in [0, 1], got {self.threshold}")
        get_aggregate(self.aggregate)


def recommended_async(policy: object) -> AsyncConfig | None:
    """The async settings `policy` recommends for itself (`async_settings`: a SmolVLA
    checkpoint whose card names the g and aggregate it was measured at), or None."""
    settings = getattr(policy, "async_settings", None)
    return settings if isinstance(settings, AsyncConfig) else None


@dataclass(frozen=True)
class ControllerStatus:
    """A copy of the controller's state for the UI and the log."""

    state: State
    instruction: str
    error: str | None  # the last policy error (first line first), cleared by `start`
    queue_size: int  # actions queued
    chunk_size: int  # H
    threshold: float  # g
    aggregate: str
    in_flight: bool
    action_step: int  # the next action step under this instruction
    actions_executed: int  # actions popped, all instructions
    chunks_received: int  # chunks merged (all instructions)
    overlaps_aggregated: int  # timesteps combined by the aggregate function
    stale_dropped: int  # actions dropped because they arrived too late
    results_ignored: int  # answers for an old instruction or request, plus rejected chunks
    errors: int
    idle_ticks: int  # queue empty while running, after the first chunk arrived
    startup_ticks: int  # queue empty while running, before the first chunk arrived
    latency_mean_s: float  # [s] over the last LATENCY_WINDOW chunks; nan before the first
    latency_p95_s: float  # [s]

    @property
    def error_line(self) -> str | None:
        """The error's first line (for a status bar); the traceback is in `error`."""
        return self.error.splitlines()[0] if self.error else None

    @property
    def waiting_ticks(self) -> int:
        """Every tick the arm held for want of an action while running."""
        return self.idle_ticks + self.startup_ticks


class AsyncController:
    """Per-tick chunk scheduling for one policy behind an `InferenceWorker`."""

    def __init__(
        self, worker: InferenceWorker, chunk_size: int, config: AsyncConfig = AsyncConfig()
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size H must be positive, got {chunk_size}")
        self.worker = worker
        self.chunk_size = chunk_size
        self._config = config
        self._lock = threading.RLock()
        self._queue = ActionQueue("", config.aggregate)
        self._state: State = "idle"
        self._error: str | None = None
        self._next_id = 0
        self._in_flight: tuple[InferenceRequest, int] | None = None  # (request, action step)
        self._action_step = 0
        self._policy_done = False
        self._got_first = False
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)  # [s]
        self._delay_ticks: int | None = None  # control ticks the last answer took to arrive
        self._ignored = self._errors = self._idle = self._startup = self._executed = 0

    # ---- commands (any thread) ----------------------------------------------------------------
    @property
    def config(self) -> AsyncConfig:
        return self._config

    def set_threshold(self, threshold: float) -> None:
        """Change g live."""
        with self._lock:
            self._config = replace(self._config, threshold=threshold)

    def set_aggregate(self, name: str) -> None:
        """Change the aggregate function live; `UnknownAggregateError` lists the valid names."""
        with self._lock:
            self._config = replace(self._config, aggregate=name)
            self._queue.aggregate = name

    def start(self, instruction: str) -> None:
        """Run `instruction` from now: drop the queue, ignore any chunk still in flight."""
        if not instruction.strip():
            raise ValueError("an instruction must not be empty")
        with self._lock:
            self._reset_run(instruction)
            self._state = "running"

    def stop(self) -> None:
        """Stop: drop the queue and the chunk in flight; the arm holds."""
        with self._lock:
            self._reset_run("")
            self._state = "idle"

    def status(self) -> ControllerStatus:
        with self._lock:
            c = self._queue.counters
            lat = np.asarray(self._latencies)
            return ControllerStatus(
                state=self._state,
                instruction=self._queue.instruction,
                error=self._error,
                queue_size=len(self._queue),
                chunk_size=self.chunk_size,
                threshold=self._config.threshold,
                aggregate=self._config.aggregate,
                in_flight=self._in_flight is not None,
                action_step=self._action_step,
                actions_executed=self._executed,
                chunks_received=c.chunks_merged,
                overlaps_aggregated=c.overlaps_aggregated,
                stale_dropped=c.stale_dropped,
                results_ignored=self._ignored + c.chunks_rejected,
                errors=self._errors,
                idle_ticks=self._idle,
                startup_ticks=self._startup,
                latency_mean_s=float(lat.mean()) if lat.size else float("nan"),
                latency_p95_s=float(np.percentile(lat, 95)) if lat.size else float("nan"),
            )

    def planned(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Queued (action steps (n,), actions (n, 6) SO-100 units, chunk ids (n,)), copied."""
        with self._lock:
            return self._queue.planned()

    @property
    def latencies_s(self) -> tuple[float, ...]:
        """Latency [s] of the chunks received (the last LATENCY_WINDOW), in order."""
        with self._lock:
            return tuple(self._latencies)

    # ---- the control tick (control thread) ------------------------------------------------------
    def step(
        self, tick: int, observe: Callable[[str], Observation], context: Any = None
    ) -> np.ndarray | None:
        """Decide control tick `tick`: the (6,) target to send, or None to hold position.

        `observe(instruction)` is called only when a request goes out and must return the
        newest observation (its `timestep` = `tick`); `context` travels with the request to
        the worker's `prepare` hook.
        """
        with self._lock:
            self._receive(self.worker.poll(tick), tick)
            if self._wants_request():
                obs = observe(self._queue.instruction)
                request = InferenceRequest(self._next_id, tick, obs, context, self._committed())
                self._next_id += 1
                self._in_flight = (request, self._action_step)
                self.worker.submit(request)
                self._receive(self.worker.poll(tick), tick)  # a zero-latency answer executes now
            popped = self._queue.pop(self._action_step)
            if popped is not None:
                self._action_step = popped[0] + 1
                self._executed += 1
                return popped[1]
            if self._state == "running":
                if self._policy_done:
                    self._state = "done"
                elif self._got_first:
                    self._idle += 1
                else:
                    self._startup += 1
            return None

    # ---- internals ------------------------------------------------------------------------------
    def _reset_run(self, instruction: str) -> None:
        self._queue.clear(instruction)
        self._in_flight = None  # its answer will not match and is ignored
        self._action_step = 0
        self._policy_done = False
        self._got_first = False
        self._error = None

    def _fail(self, error: str) -> None:
        """Hold: drop the queue, stop asking, keep the error for `status` (and the log)."""
        log.error("policy error, holding until the next instruction: %s", error)
        self._errors += 1
        self._error = error
        self._queue.clear(self._queue.instruction)
        self._state = "error"

    def _committed(self) -> np.ndarray:
        """(n, 6): the queued actions from the current action step on that will execute
        before an answer requested now arrives, judged by the last answer's delay."""
        steps, actions, _ = self._queue.planned()
        actions = actions[steps >= self._action_step]
        return actions[: self._delay_ticks or 0]

    def _wants_request(self) -> bool:
        return (
            self._state == "running"
            and not self._policy_done
            and self._in_flight is None
            and self._queue.should_request(self.chunk_size, self._config.threshold)
        )

    def _receive(self, results: list[InferenceResult], tick: int) -> None:
        for r in results:
            if self._in_flight is None or r.request_id != self._in_flight[0].request_id:
                self._ignored += 1  # an answer for a dropped instruction
                continue
            request, step = self._in_flight
            self._in_flight = None
            self._delay_ticks = max(0, tick - request.tick)
            if r.error is not None:
                self._fail(r.error)
                continue
            assert r.chunk is not None
            offset = r.chunk.start_timestep - request.obs.timestep
            chunk = replace(r.chunk, start_timestep=step + offset)
            try:
                report = self._queue.merge(chunk, self._action_step)
            except ValueError as e:
                self._fail(f"{type(e).__name__}: {e}")
                continue
            if not report.accepted:
                self._fail(
                    f"the policy answered for instruction {r.chunk.instruction!r}, "
                    f"asked for {request.obs.task!r}"
                )
                continue
            self._latencies.append(r.latency_s)
            self._got_first = True
            self._policy_done = self._policy_done or r.chunk.done


__all__ = [
    "AGGREGATE_FUNCTIONS",
    "AsyncConfig",
    "AsyncController",
    "ControllerStatus",
    "InferenceRequest",
    "InferenceResult",
    "InlineWorker",
    "ThreadWorker",
    "recommended_async",
]
