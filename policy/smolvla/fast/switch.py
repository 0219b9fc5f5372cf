"""Stock now, the fast path when it is ready: a `SmolVLAPolicy` that upgrades itself in the
background without ever blocking inference.

`FastSwitch(stock, "fast", make_batch, lock)` serves the stock policy at once. `start()` builds
the fast copy (`fast.accelerate.accelerate`), warms it up on `make_batch()` and, for presets that
are meant to be equivalent, checks it against stock on that batch and a fixed noise (relative
error <= `VERIFY_TOL`), all on a daemon thread; then `policy` turns into the fast copy. On any
failure it stays stock, warns (`FastPathWarning`) and logs, and `status()` says why.

Thread-safety: `policy` is read under the caller's `lock` (one inference at a time); the
switch itself happens under the same lock. The background work runs without the lock (it
only reads the stock weights; SmolVLA's `predict_action_chunk` mutates nothing shared but its
ACTION queue, which the checking call never touches), except `make_batch`, called under the
lock because the tokenizer inside lerobot's preprocessor is not safe to share across threads.
Both threads compete for the same cores while the fast path warms up (a few seconds at full
size, plus one stock chunk for the check): the stock chunks of that window take longer.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from collections.abc import Callable
from typing import Any, Final

import torch
from lerobot.policies.smolvla import SmolVLAPolicy

from policy.smolvla.fast import accelerate as sf
from policy.smolvla.fast.packed import packing_available

log = logging.getLogger(__name__)

VERIFY_TOL: Final = 0.01  # max rel. error of an equivalent preset vs stock on the warm-up batch
_REASON_CHARS: Final = 160  # how much of a failure reason `status()` shows


class FastPathMismatch(RuntimeError):
    """The fast copy's chunk is off stock's by more than `VERIFY_TOL` on the warm-up batch."""


class FastSwitch:
    """Which policy serves: stock until the fast path is built, warm and checked.

    `state`: "stock" (by request), "warming", "fast", "failed" or "unsupported" (not on CPU).
    Attributes after the warm-up: `warm_up_s` [s] (build + warm-up + check), `rel_error`
    (fast vs stock on the warm-up batch, or None when not checked), `reason` (why stock).
    """

    def __init__(
        self,
        stock: SmolVLAPolicy,
        preset: str | None,
        make_batch: Callable[[], dict[str, Any]],
        lock: threading.Lock,
        *,
        device: str = "cpu",
        verify: bool = True,
    ) -> None:
        self.stock = stock
        self.preset = None if preset is None else sf.get_preset(preset)  # ValueError lists names
        self._make_batch = make_batch
        self._lock = lock
        self._verify = verify
        self.handle: sf.FastHandle | None = None
        self.warm_up_s: float | None = None
        self.rel_error: float | None = None
        self.reason: str | None = None
        self.done = threading.Event()  # set once the fast path is serving or has failed
        self._thread: threading.Thread | None = None
        if self.preset is None or self.preset.is_stock:
            self.state = "stock"
            self.done.set()
        elif torch.device(device).type != "cpu":
            self.state = "unsupported"
            self.reason = f"the fast path is for CPU; the policy runs on {device}"
            self.done.set()
        elif self.preset.packed_linear and (why := packing_available()):
            self.state = "unsupported"  # e.g. an AVX2-only CPU: bf16 there is slower anyway
            self.reason = f"this CPU cannot run preset {self.preset.name}: {why}"
            self.done.set()
        else:
            self.state = "warming"

    @property
    def policy(self) -> SmolVLAPolicy:
        """The policy that serves the next chunk (read it under the lock)."""
        handle = self.handle
        if self.state == "fast" and handle is not None and handle.fast is not None:
            return handle.fast
        return self.stock

    def start(self) -> threading.Thread | None:
        """Build and warm up the fast path on a daemon thread; returns it (None: nothing to do)."""
        if self.state != "warming" or self._thread is not None:
            return None
        name = f"smolvla-fast-{self.preset.name}"
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        return self._thread

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the fast path serves or has failed; True when it serves."""
        self.done.wait(timeout)
        return self.state == "fast"

    def status(self) -> str:
        """A short line for the UI, e.g. "fast (fast: bf16, SDPA, ...)"."""
        if self.state == "stock":
            return "stock (by request)"
        if self.state == "warming":
            return f"stock (fast path warming up: {self.preset.name})"
        if self.state == "fast":
            threads = self.thread_summary(short=True)
            threads = f"; threads now: {threads}" if threads else ""
            return f"fast ({self.preset.name}: {self.preset.summary}{threads})"
        reason = self.reason or "unknown"
        if len(reason) > _REASON_CHARS:
            reason = reason[: _REASON_CHARS - 3] + "..."
        if self.state == "unsupported":
            return f"stock ({reason})"
        return f"stock (fast path failed: {reason})"

    def thread_summary(self, short: bool = False) -> str:
        """The adaptive thread choice per phase, e.g. "vision 2 threads (2: 410 ms, 1: 690
        ms), ..." (`short`: "vision 2, KV fill 1, denoise step 2"); "" when the preset pins its
        threads or the fast path does not serve."""
        handle = self.handle
        choosers = handle.thread_choosers if handle is not None and self.state == "fast" else ()
        return ", ".join(c.short() if short else c.summary() for c in choosers)

    def reset(self) -> None:
        """Forget lerobot's per-episode queues of the fast copy too."""
        handle = self.handle
        if handle is not None and handle.fast is not None:
            handle.fast.reset()

    # ---- the background work -------------------------------------------------------------
    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", sf.FastPathWarning)  # reported by _fail instead
                handle = sf.accelerate(self.stock, self.preset)
            if handle.fast is None:
                self._fail(handle.fallback_reason or "the fast copy was not built")
                return
            with self._lock:
                batch = self._make_batch()
            with torch.inference_mode():  # the first chunk on the fast copy (oneDNN set-up)
                handle.fast.predict_action_chunk(dict(batch))
            self._check(handle, batch)
            for chooser in handle.thread_choosers:
                chooser.reset()  # warm-up times include set-up and the stock check's contention
        except FastPathMismatch as e:  # a measured refusal, not a bug: no traceback
            self._fail(str(e))
            return
        except Exception as e:  # noqa: BLE001 - reported (warning, log, status); stock serves
            log.exception("smolvla fast path %s failed; stock serves", self.preset.name)
            self._fail(f"{type(e).__name__}: {e}")
            return
        with self._lock:
            self.handle = handle
            self.warm_up_s = time.perf_counter() - t0
            self.state = "fast"
        err = "" if self.rel_error is None else f", {self.rel_error:.2%} rel. error vs stock"
        log.info("smolvla fast path %s serves (ready in %.1f s%s)", self.preset.name,
                 self.warm_up_s, err)  # fmt: skip
        self.done.set()

    def _check(self, handle: sf.FastHandle, batch: dict[str, Any]) -> None:
        """Fast vs stock on `batch` with a fixed noise; raises when they disagree."""
        cfg = self.stock.config
        noise = torch.randn(
            1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(0)
        )
        with torch.inference_mode():
            fast = handle.fast.predict_action_chunk(dict(batch), noise=noise.clone())
            if not torch.isfinite(fast).all():
                raise RuntimeError("the fast path returned NaN/Inf on the warm-up batch")
            if not (
                self._verify and self.preset.num_steps is None and self.preset.image_pad is None
            ):
                return
            stock = self.stock.predict_action_chunk(dict(batch), noise=noise.clone())
        self.rel_error = sf.relative_error(fast, stock)
        if not self.rel_error <= VERIFY_TOL:
            raise FastPathMismatch(
                f"{self.rel_error:.2%} off stock on the warm-up batch, over {VERIFY_TOL:.0%}"
            )

    def _fail(self, reason: str) -> None:
        msg = f"smolvla fast path {self.preset.name} not used, stock serves: {reason}"
        warnings.warn(msg, sf.FastPathWarning, stacklevel=2)
        log.warning(msg)
        self.reason = reason
        self.state = "failed"
        self.done.set()  # last: a waiter sees the reason and the log line
