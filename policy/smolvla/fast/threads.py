"""Intra-op thread counts of the fast path's phases: fixed, or chosen per call by measured time.

torch's intra-op pool (OpenMP) splits each op across its threads and waits at a barrier for the
slowest one. On a quiet 2-core CPU two threads are fastest everywhere; when another process,
the browser or the app's own threads (sim, rendering, UI) take a core, every barrier waits for a
preempted thread: with one other process spinning, a denoise step took 230 ms on two threads
against 100 ms on one, and up to 5x more in earlier runs (benchmarks/README.md, "SmolVLA,
fast path"). Which count wins depends on the moment, so the default fast preset measures
instead of guessing:

- `ThreadChooser` keeps, per phase, the recent call times [s] on 1 thread and on all of them;
  each call runs on the faster, and now and then a probe re-tries the other.
- The denoise step explores on its own; its probes are cheap (3 of a chunk's 10 steps). A taken
  core shows in the all-threads times themselves (they rise above the 1-thread estimate and the
  choice flips at once), so on all threads it probes 1 thread only every `probe_max` (64)
  steps, a safety net. A freed core does not show in 1-thread times, so on 1 thread it probes
  every `probe_every` steps, doubling while the probe keeps losing. Any switch starts the
  schedule afresh.
- The vision tower and the KV fill run once per chunk, and a probe of the vision tower on 1
  thread costs 0.25-0.3 s on a quiet host: those slow chunks were the only ones that let the
  app's queue run dry there (benchmarks/README.md, "The app's queue"). So they *follow* the
  denoise step: they probe the other count only when the denoise step clearly prefers it
  (`leaning`), or every `probe_max` (128) chunks as a safety net.
- `use_adaptive_threads` gives the vision tower, the KV fill and the denoise step one chooser
  each; `use_small_op_threads` pins the KV fill and the denoise step to `n` threads.

`few_threads(n)` is the process-wide switch both use (`torch.set_num_threads` is per process).
"""

from __future__ import annotations

import functools
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from lerobot.policies.smolvla import SmolVLAPolicy

from policy.smolvla.fast.checks import VISION, resolve

_threads_lock = threading.Lock()
_threads_users = 0
_threads_saved = 0


@contextmanager
def few_threads(n: int) -> Iterator[None]:
    """Run the body with `n` intra-op threads, then restore the process setting.

    `torch.set_num_threads` is process-wide (while any user is inside, every torch op of the
    process runs on `n` threads), so nested and concurrent users share one count: the first
    sets `n`, the last restores what was there before.
    """
    global _threads_users, _threads_saved
    with _threads_lock:
        if _threads_users == 0:
            _threads_saved = torch.get_num_threads()
            torch.set_num_threads(n)
        _threads_users += 1
    try:
        yield
    finally:
        with _threads_lock:
            _threads_users -= 1
            if _threads_users == 0:
                torch.set_num_threads(_threads_saved)


def process_threads() -> int:
    """The process's intra-op thread count, as it is outside any `few_threads` block."""
    with _threads_lock:
        return _threads_saved if _threads_users else torch.get_num_threads()


class ThreadChooser:
    """Picks 1 or `many` intra-op threads for one phase from the measured call times [s].

    The estimate of a count is the median of its last `keep` calls (one slow call, a moment of
    stolen CPU, does not flip the choice; a lasting change does within two calls). A probe runs
    `probe_calls` calls on the other count and replaces that count's samples with them.

    On its own it tries both counts first; then, while `many` threads are best, it probes every
    `probe_max` calls, and while 1 is, every `probe_every` calls at first, the interval doubling
    (up to `probe_max`) after each probe that loses clearly (by more than `tie`). A switch, by a
    probe or by the current count's own times, starts that schedule afresh.

    With `follow` (the chooser of a phase with cheaper probes, under the same load) it starts on
    `many` and probes the other count only when `follow` leans to that count, at most every
    `probe_every` calls (doubling while such probes lose), or every `probe_max` calls.

    Not thread-safe: one inference at a time (the backend's lock) calls `pick` and `record`.
    """

    def __init__(
        self,
        name: str,
        many: int,
        probe_every: int = 8,
        probe_max: int = 64,
        probe_calls: int = 1,
        keep: int = 3,
        tie: float = 0.1,
        follow: ThreadChooser | None = None,
    ) -> None:
        if many < 1 or probe_every < 1 or probe_max < probe_every or probe_calls < 1 or keep < 1:
            raise ValueError(f"bad ThreadChooser({name!r}, {many}, {probe_every}, {probe_max})")
        self.name = name
        self.candidates: tuple[int, ...] = (many, 1) if many > 1 else (1,)
        self.samples: dict[int, deque[float]] = {n: deque(maxlen=keep) for n in self.candidates}
        self.calls = dict.fromkeys(self.candidates, 0)
        self.probe_every, self.probe_max, self.probe_calls = probe_every, probe_max, probe_calls
        self.tie = tie
        self.follow = follow
        self._interval = probe_every
        self._since_probe = 0
        self._probing: int | None = None
        self._probe: list[float] = []
        self._summary, self._short = self._describe()

    def estimate_s(self, n: int) -> float | None:
        """The median of the last calls on `n` threads [s], None before the first."""
        return statistics.median(self.samples[n]) if self.samples[n] else None

    @property
    def best(self) -> int:
        """The count with the lowest estimate; untried counts first (a follower: `many` until
        it has tried something)."""
        tried = [n for n in self.candidates if self.samples[n]]
        if not tried or (self.follow is None and len(tried) < len(self.candidates)):
            return next(n for n in self.candidates if n not in tried)
        return min(tried, key=lambda n: self.estimate_s(n) or 0.0)

    def leaning(self) -> int | None:
        """The count whose estimate beats the other's by more than `tie`; None while a count is
        untried or the two are too close to call."""
        est = [self.estimate_s(n) for n in self.candidates]
        if len(est) < 2 or est[0] is None or est[1] is None:
            return None
        if est[0] * (1 + self.tie) < est[1]:
            return self.candidates[0]
        if est[1] * (1 + self.tie) < est[0]:
            return self.candidates[1]
        return None

    def pick(self) -> int:
        """The thread count for the next call: the best, or the other one during a probe."""
        if self._probing is not None:
            return self._probing
        best = self.best
        if len(self.candidates) > 1 and self._probe_due(best):
            self._probing, self._probe = next(n for n in self.candidates if n != best), []
            return self._probing
        return best

    def _probe_due(self, best: int) -> bool:
        if self.follow is None:
            return self._since_probe >= (self.probe_max if best > 1 else self._interval)
        if self._since_probe >= self.probe_max:
            return True
        other = next(n for n in self.candidates if n != best)
        if self.follow.leaning() != other:
            return False
        return not self.samples[other] or self._since_probe >= self._interval

    def record(self, n: int, seconds: float) -> None:
        """One call on `n` threads took `seconds`."""
        self._record(n, seconds)
        self._summary, self._short = self._describe()

    def reset(self) -> None:
        """Forget every sample (e.g. those of a warm-up, which include one-off set-up)."""
        for q in self.samples.values():
            q.clear()
        self.calls = dict.fromkeys(self.candidates, 0)
        self._interval, self._since_probe = self.probe_every, 0
        self._probing, self._probe = None, []
        self._summary, self._short = self._describe()

    def _record(self, n: int, seconds: float) -> None:
        self.calls[n] += 1
        if n != self._probing:
            tried, before = all(self.samples.values()), self.best
            self.samples[n].append(seconds)
            self._since_probe += 1
            if tried and self.best != before:  # flipped on its own times: a new schedule
                self._since_probe, self._interval = 0, self.probe_every
            return
        self._probe.append(seconds)
        if len(self._probe) < self.probe_calls:
            return
        current = next(c for c in self.candidates if c != n)
        now = self.estimate_s(current) or float("inf")
        probe = statistics.median(self._probe)
        self.samples[n].clear()
        self.samples[n].extend(self._probe)
        self._probing, self._since_probe = None, 0
        if probe < now:  # switched; on 1 thread now, all of them are re-tried soon
            self._interval = self.probe_every
        elif (n > 1 or self.follow is not None) and probe > (1 + self.tie) * now:  # in vain
            self._interval = min(2 * self._interval, self.probe_max)

    def summary(self) -> str:
        """E.g. "denoise step 2 threads (2: 31 ms, 1: 44 ms)", as of the last `record` (safe to
        read from another thread while calls run)."""
        return self._summary

    def short(self) -> str:
        """E.g. "denoise step 2", as of the last `record` (any thread)."""
        return self._short

    def _describe(self) -> tuple[str, str]:
        est = {n: self.estimate_s(n) for n in self.candidates}
        times = ", ".join(f"{n}: {t * 1e3:.0f} ms" for n, t in est.items() if t is not None)
        best = self.best
        long = f"{self.name} {best} thread{'s' * (best > 1)} ({times or 'untried'})"
        return long, f"{self.name} {best}"


def _timed(
    fn: Callable[..., Any], chooser: ThreadChooser, comparable: Callable[..., bool] | None = None
) -> Callable[..., Any]:
    """`fn` run under `few_threads(chooser.pick())`, its time recorded when `comparable(...)`
    (default always): a call that does extra one-off work must not count as a sample."""

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        n = chooser.pick()
        with few_threads(n):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            dt = time.perf_counter() - t0
        if comparable is None or comparable(*args, **kwargs):
            chooser.record(n, dt)
        return out

    return call


def use_adaptive_threads(policy: SmolVLAPolicy) -> list[ThreadChooser]:
    """A `ThreadChooser` each for the vision tower, the KV fill and the denoise step of
    `policy` (a fast copy whose denoise step is `ExpertStep`, so the phases never nest)."""
    many = process_threads()
    model, vwe = policy.model, policy.model.vlm_with_expert
    vision = resolve(policy, VISION)
    denoise = ThreadChooser("denoise step", many, probe_calls=3)  # 9 comparable steps a chunk
    choosers = [  # the once-per-chunk phases probe when the denoise step's times say so
        ThreadChooser("vision", many, probe_max=128, follow=denoise),
        ThreadChooser("KV fill", many, probe_max=128, follow=denoise),
        denoise,
    ]
    vision.forward = _timed(vision.forward, choosers[0])
    vwe.forward = _timed(vwe.forward, choosers[1])
    last_cache: list[Any] = [None]

    def same_chunk(*_: Any, past_key_values: Any = None, **__: Any) -> bool:
        # the first step of a chunk also builds the per-chunk constants: not a fair sample
        same = past_key_values is last_cache[0]
        last_cache[0] = past_key_values
        return same

    model.denoise_step = _timed(model.denoise_step, choosers[2], same_chunk)
    return choosers


def use_small_op_threads(policy: SmolVLAPolicy, n: int) -> None:
    """The KV fill and the denoise steps on `n` threads; the vision tower keeps the process
    setting."""
    vwe, model = policy.model.vlm_with_expert, policy.model

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def call(*args: Any, **kwargs: Any) -> Any:
            with few_threads(n):
                return fn(*args, **kwargs)

        return call

    vwe.forward = wrap(vwe.forward)
    model.denoise_step = wrap(model.denoise_step)


__all__ = [
    "ThreadChooser",
    "few_threads",
    "process_threads",
    "use_adaptive_threads",
    "use_small_op_threads",
]
