"""`ActionQueue`: timestep-indexed joint targets for one instruction, fed by action chunks.

Semantics follow lerobot's async robot client (`async_inference/robot_client.py`): merging a
chunk drops the timesteps already executed, appends the new ones and combines the timesteps
both cover with a named aggregate function (`AGGREGATE_FUNCTIONS`, lerobot's weights). A chunk
made for another instruction is rejected and counted. Timesteps here are *action steps*: the
index of an action in the sequence executed under the current instruction (see
`policy.runtime.controller`). Actions are (6,) SO-100 units. Not thread-safe: its owner locks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final, NamedTuple

import numpy as np

from policy.types import ActionChunk

#: (old (n, 6), new (n, 6)) -> (n, 6): how two predictions for the same timesteps combine.
AggregateFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: The weights of lerobot 0.6.1 (`async_inference/configs.py`), by name.
AGGREGATE_FUNCTIONS: Final[dict[str, AggregateFn]] = {
    "weighted_average": lambda old, new: 0.3 * old + 0.7 * new,
    "latest_only": lambda old, new: new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "conservative": lambda old, new: 0.7 * old + 0.3 * new,
}


class UnknownAggregateError(ValueError):
    """An aggregate function name that is not in `AGGREGATE_FUNCTIONS`; the message lists them."""


def get_aggregate(name: str) -> AggregateFn:
    """The aggregate function `name`; `UnknownAggregateError` lists the valid ones."""
    try:
        return AGGREGATE_FUNCTIONS[name]
    except KeyError:
        valid = ", ".join(AGGREGATE_FUNCTIONS)
        raise UnknownAggregateError(
            f"unknown aggregate function {name!r}; valid names: {valid}"
        ) from None


class MergeReport(NamedTuple):
    """What one `ActionQueue.merge` did, in actions (timesteps)."""

    accepted: bool  # False: the chunk was for another instruction and was ignored
    added: int  # timesteps the queue did not hold before
    aggregated: int  # timesteps combined with a queued action
    stale: int  # timesteps of the chunk already executed (< current), dropped


class QueueCounters(NamedTuple):
    """Totals since the queue was made (`clear` keeps them)."""

    chunks_merged: int
    overlaps_aggregated: int  # timesteps combined by the aggregate function
    stale_dropped: int  # actions dropped because their timestep had passed
    chunks_rejected: int  # chunks for an instruction other than the queue's


class ActionQueue:
    """Contiguous, increasing timesteps `start .. start + n - 1` with one (6,) action each."""

    def __init__(self, instruction: str = "", aggregate: str = "weighted_average") -> None:
        self._aggregate_name = aggregate
        self._aggregate = get_aggregate(aggregate)
        self._instruction = instruction
        self._start = 0  # timestep of the first queued action
        self._actions = np.zeros((0, 6))  # (n, 6) SO-100 units
        self._chunk_ids = np.zeros(0, dtype=np.int64)  # (n,) the last chunk that wrote each
        self._chunk_count = 0
        self._merged = self._aggregated = self._stale = self._rejected = 0

    # ---- reading --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._actions)

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def aggregate(self) -> str:
        return self._aggregate_name

    @aggregate.setter
    def aggregate(self, name: str) -> None:
        self._aggregate = get_aggregate(name)
        self._aggregate_name = name

    @property
    def first_timestep(self) -> int | None:
        """Timestep of the next queued action, None when empty."""
        return self._start if len(self) else None

    def timesteps(self) -> np.ndarray:
        """(n,) timesteps of the queued actions."""
        return self._start + np.arange(len(self))

    def planned(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (timesteps (n,), actions (n, 6), chunk ids (n,)): what will execute."""
        return self.timesteps(), self._actions.copy(), self._chunk_ids.copy()

    @property
    def counters(self) -> QueueCounters:
        return QueueCounters(self._merged, self._aggregated, self._stale, self._rejected)

    def should_request(self, chunk_size: int, threshold: float) -> bool:
        """True when `len / chunk_size <= threshold` (g; g = 0: only when empty)."""
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        return len(self) / chunk_size <= threshold

    # ---- changing -------------------------------------------------------------------------
    def clear(self, new_instruction: str) -> None:
        """Drop every queued action; from now on accept chunks for `new_instruction` only."""
        self._instruction = new_instruction
        self._actions = np.zeros((0, 6))
        self._chunk_ids = np.zeros(0, dtype=np.int64)

    def merge(self, chunk: ActionChunk, current_timestep: int) -> MergeReport:
        """Add `chunk` (its actions at `chunk.start_timestep ..`), given that `current_timestep`
        is the next one to execute: earlier timesteps are dropped, overlaps aggregated.

        Raises `ValueError` if the result would not be contiguous (the chunk starts after the
        end of a non-empty queue, or ends before its start).
        """
        if chunk.instruction != self._instruction:
            self._rejected += 1
            return MergeReport(False, 0, 0, 0)
        self._drop_before(current_timestep)
        h = len(chunk.actions)
        skip = min(max(0, current_timestep - chunk.start_timestep), h)
        new = np.asarray(chunk.actions[skip:], dtype=np.float64)  # (m, 6)
        s = chunk.start_timestep + skip
        self._stale += skip
        self._merged += 1
        self._chunk_count += 1
        cid = self._chunk_count
        if len(new) == 0:
            return MergeReport(True, 0, 0, skip)
        if len(self) == 0:
            self._start, self._actions = s, new.copy()
            self._chunk_ids = np.full(len(new), cid, dtype=np.int64)
            self.check_invariant()
            return MergeReport(True, len(new), 0, skip)
        q0, q1 = self._start, self._start + len(self)  # queued [q0, q1)
        c0, c1 = s, s + len(new)  # chunk [c0, c1)
        if c0 > q1 or c1 < q0:
            raise ValueError(
                f"chunk timesteps {c0}..{c1 - 1} leave a gap to the queue {q0}..{q1 - 1}; "
                "ActionChunk.start_timestep must be the observation's timestep"
            )
        lo, hi = min(q0, c0), max(q1, c1)
        actions = np.empty((hi - lo, 6))  # (n', 6)
        ids = np.empty(hi - lo, dtype=np.int64)
        actions[q0 - lo : q1 - lo] = self._actions
        ids[q0 - lo : q1 - lo] = self._chunk_ids
        o0, o1 = max(q0, c0), min(q1, c1)  # overlap [o0, o1)
        actions[c0 - lo : c1 - lo] = new
        if o1 > o0:
            old = self._actions[o0 - q0 : o1 - q0]
            actions[o0 - lo : o1 - lo] = self._aggregate(old, new[o0 - c0 : o1 - c0])
        ids[c0 - lo : c1 - lo] = cid
        self._start, self._actions, self._chunk_ids = lo, actions, ids
        overlap = max(0, o1 - o0)
        self._aggregated += overlap
        self.check_invariant()
        return MergeReport(True, len(new) - overlap, overlap, skip)

    def pop(self, timestep: int) -> tuple[int, np.ndarray] | None:
        """The next action at or after `timestep` as (its timestep, (6,) copy), or None when
        empty. Queued actions before `timestep` are dropped as stale."""
        self._drop_before(timestep)
        if len(self) == 0:
            return None
        t, action = self._start, self._actions[0].copy()
        self._start += 1
        self._actions = self._actions[1:]
        self._chunk_ids = self._chunk_ids[1:]
        return t, action

    def check_invariant(self) -> None:
        """Raise `AssertionError` unless the queue is (n, 6) finite with one id per action.

        Timesteps are contiguous and increasing by construction (`start + arange(n)`): merge
        refuses a chunk that would leave a gap.
        """
        a = self._actions
        if a.ndim != 2 or a.shape[1] != 6 or len(self._chunk_ids) != len(a):
            raise AssertionError(f"queue shapes broken: {a.shape}, ids {self._chunk_ids.shape}")
        if not np.all(np.isfinite(a)):
            raise AssertionError("queue holds NaN or Inf actions")

    def _drop_before(self, timestep: int) -> None:
        n = min(max(0, timestep - self._start), len(self))
        if n:
            self._stale += n
            self._start += n
            self._actions = self._actions[n:]
            self._chunk_ids = self._chunk_ids[n:]
        if len(self) == 0:
            self._start = max(self._start, timestep)
