"""The live policy loop: one policy behind a `ThreadWorker`, an `AsyncController`, and the
`PolicyDriver` that the sim thread calls every control tick.

Instructions are checked here before anything moves: empty or over-long text, and (for the
scripted expert) text it cannot act on, are refused with a message for the UI. Latency [s] is
an optional compute latency added to every call, for experiments and classroom demos.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import mujoco
import numpy as np

from app.limits import INSTRUCTION_MAX_CHARS
from app.runtime.observe import SnapshotCameras, observation
from policy.expert.instructions import parse_instruction
from policy.runtime.controller import (
    AsyncConfig,
    AsyncController,
    ControllerStatus,
    recommended_async,
)
from policy.runtime.latency import LatencyPolicy
from policy.runtime.workers import ThreadWorker
from policy.types import Policy
from scenes.env import TabletopEnv

log = logging.getLogger(__name__)


class InstructionRefused(ValueError):
    """The instruction cannot be run; the message says why and what would work."""


class PolicyDriver:
    """`app.runtime.sim_thread.Driver` that asks the controller for each tick's target."""

    def __init__(self, runtime: PolicyRuntime) -> None:
        self.runtime = runtime

    def next_target(self, env: TabletopEnv) -> np.ndarray | None:
        snap = env.snapshot()
        controller = self.runtime.controller
        return controller.step(env.tick, lambda task: observation(snap, task), context=snap)

    def on_reset(self, env: TabletopEnv) -> None:
        self.runtime.controller.stop()


class PolicyRuntime:
    """Owns the policy, its worker thread and the controller; swappable while the app runs."""

    def __init__(
        self,
        model: mujoco.MjModel,
        policy: Policy,
        config: AsyncConfig,
        on_images: Callable[[dict[str, np.ndarray]], None] | None = None,
    ) -> None:
        """`on_images`: gets the camera images the worker renders for each request (camera ->
        (H, W, 3) uint8), on the worker thread."""
        self.model = model
        self.on_images = on_images
        self._lock = threading.Lock()
        self._slow: LatencyPolicy | None = None  # the worker's wrapper: added latency, live
        self.policy = policy
        self.worker = self._make_worker(policy)
        self.controller = AsyncController(self.worker, policy.chunk_size, config)
        self.driver = PolicyDriver(self)

    def _make_worker(self, policy: Policy) -> ThreadWorker:
        latency_s = self._slow.latency_s if self._slow is not None else 0.0
        self._slow = LatencyPolicy(policy, latency_s)
        cameras = SnapshotCameras(self.model, policy.cameras, on_images=self.on_images)
        return ThreadWorker(self._slow, prepare=cameras)

    # ---- instructions ------------------------------------------------------------------------
    def check_instruction(self, text: str) -> str:
        """The cleaned instruction, or `InstructionRefused` with the reason."""
        text = " ".join(text.split())
        if not text:
            raise InstructionRefused(
                "Type an instruction first, e.g. 'put the red cube in the bin'."
            )
        if len(text) > INSTRUCTION_MAX_CHARS:
            raise InstructionRefused(
                f"That instruction has {len(text)} characters; the limit is "
                f"{INSTRUCTION_MAX_CHARS}."
            )
        if self.policy.name == "scripted":
            try:
                parse_instruction(text)
            except ValueError as e:
                raise InstructionRefused(str(e)) from e
        return text

    def run(self, text: str) -> str:
        """Start following `text` (drops the queue and any chunk in flight)."""
        text = self.check_instruction(text)
        self.controller.start(text)
        log.info("instruction: %s", text)
        return text

    def stop(self) -> None:
        self.controller.stop()

    def status(self) -> ControllerStatus:
        return self.controller.status()

    # ---- live settings -------------------------------------------------------------------------
    @property
    def latency_s(self) -> float:
        return self._slow.latency_s if self._slow is not None else 0.0

    def set_latency(self, latency_s: float) -> None:
        """Add `latency_s` [s] of compute to every policy call from the next chunk on (0 =
        none); a run goes on. ValueError for a value that is not finite or out of range."""
        with self._lock:
            assert self._slow is not None
            self._slow.latency_s = latency_s

    def swap_policy(self, policy: Policy) -> None:
        """Replace the running policy without a restart; the current run stops. The async
        settings become the ones the new policy recommends (`recommended_async`), if it names
        any; otherwise the current ones stay."""
        with self._lock:
            self._swap(policy)

    def _swap(self, policy: Policy) -> None:
        old_worker = self.worker
        config = recommended_async(policy) or self.controller.config
        self.policy = policy
        self.worker = self._make_worker(policy)
        self.controller.stop()
        self.controller = AsyncController(self.worker, policy.chunk_size, config)
        threading.Thread(target=old_worker.close, daemon=True).start()

    def close(self) -> None:
        self.controller.stop()
        self.worker.close()
