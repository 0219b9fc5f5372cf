"""`LatencyPolicy`: a wrapper whose `infer` takes at least `latency_s` of wall time, for live
experiments with a slow policy (headless eval emulates latency in sim time instead: see
`policy.runtime.controller.InlineWorker`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Final

import numpy as np

from policy.types import ActionChunk, Observation, Policy

MAX_LATENCY_S: Final = 10.0  # [s] the most added latency a person may ask for


def check_latency(latency_s: float) -> float:
    """`latency_s` [s] as a float if it is finite and in [0, MAX_LATENCY_S], else ValueError."""
    value = float(latency_s)
    if not 0.0 <= value <= MAX_LATENCY_S:  # NaN fails too
        raise ValueError(f"added latency must be 0 to {MAX_LATENCY_S:g} s, got {latency_s}")
    return value


class LatencyPolicy:
    """Calls `policy.infer`, then sleeps the rest of `latency_s` [s]; timings gain `latency`.

    `latency_s` may be changed from any thread while it runs: the chunk being computed keeps
    the latency it started with, the next one uses the new value (0 = no wait)."""

    def __init__(self, policy: Policy, latency_s: float = 0.0) -> None:
        self.policy = policy
        self.latency_s = latency_s
        self.chunk_size = policy.chunk_size
        self.cameras = policy.cameras
        self.needs_cubes = policy.needs_cubes

    @property
    def latency_s(self) -> float:
        return self._latency_s

    @latency_s.setter
    def latency_s(self, value: float) -> None:
        self._latency_s = check_latency(value)

    @property
    def name(self) -> str:
        extra = f"+{self._latency_s:g}s" if self._latency_s else ""
        return f"{self.policy.name}{extra}"

    def infer(self, obs: Observation) -> ActionChunk:
        return self._timed(lambda: self.policy.infer(obs))

    def infer_after(self, obs: Observation, queued: np.ndarray) -> ActionChunk:
        """Pass the committed prefix on (`policy.runtime.workers.ContinuingPolicy`) if the wrapped
        policy continues queues; otherwise a plain `infer`."""
        inner = getattr(self.policy, "infer_after", None)
        if inner is None:
            return self.infer(obs)
        return self._timed(lambda: inner(obs, queued))

    def _timed(self, call: Callable[[], ActionChunk]) -> ActionChunk:
        latency_s = self._latency_s  # as it was when this chunk started
        t0 = time.perf_counter()
        chunk = call()
        remaining = latency_s - (time.perf_counter() - t0)
        if remaining > 0:
            time.sleep(remaining)
        if not latency_s:
            return chunk
        total = time.perf_counter() - t0
        return replace(chunk, timings={**chunk.timings, "latency": total})

    def reset(self) -> None:
        self.policy.reset()
