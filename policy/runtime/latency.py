"""`LatencyPolicy`: a wrapper whose `infer` takes at least `latency_s` of wall time, for live
experiments with a slow policy (headless eval emulates latency in sim time instead: see
`policy.runtime.controller.InlineWorker`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from policy.types import ActionChunk, Observation, Policy


class LatencyPolicy:
    """Calls `policy.infer`, then sleeps the rest of `latency_s` [s]; timings gain `latency`."""

    def __init__(self, policy: Policy, latency_s: float) -> None:
        if not latency_s >= 0.0:
            raise ValueError(f"latency_s must be >= 0 [s], got {latency_s}")
        self.policy = policy
        self.latency_s = float(latency_s)
        self.name = f"{policy.name}+{latency_s:g}s"
        self.chunk_size = policy.chunk_size
        self.cameras = policy.cameras
        self.needs_cubes = policy.needs_cubes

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
        t0 = time.perf_counter()
        chunk = call()
        remaining = self.latency_s - (time.perf_counter() - t0)
        if remaining > 0:
            time.sleep(remaining)
        total = time.perf_counter() - t0
        return replace(chunk, timings={**chunk.timings, "latency": total})

    def reset(self) -> None:
        self.policy.reset()
