"""A SmolVLA finetune as a job: lerobot's trainer (`lerobot-train`) in a subprocess, offline.

`FinetuneJob(request).start()` (what to train: `policy.train.request.FinetuneRequest`)
checks the datasets (no episodes -> `NoEpisodesError`) and the base, takes the
one-finetune-at-a-time lock (else `FinetuneBusy`), snapshots the datasets under their writer
locks into `<out>.dataset` (one is copied, several merged), so episodes saved into them later,
or a trash, cannot change the run, then runs `lerobot-train` on the snapshot in its own
process group and parses its log (`step:N ... loss:X`) into `progress()`
snapshots. `cancel()` terminates the group; the checkpoints saved before stay intact. The CLI
(`app/cli/finetune.py`) and the UI panel use this same class. Bases: `tiny` (a tiny SmolVLA
from scratch on a locally built SmolVLM), a checkpoint PATH (`--policy.path`), or a Hub id
(online only). lerobot 0.6.1 normalizes with the training dataset's stats also when finetuning
from a path (the lerobot#1763 fix); a local checkpoint base keeps its own instead, written
into the snapshot (`policy.train.norm`, `norm_stats`); after training the checkpoint's action
stats are compared with the snapshot's, loudly. A base whose card names async settings (the
starter: g and the aggregate it was measured at) passes them on: each checkpoint saved gets a
`card.json` naming them, so a finetuned starter runs, and is evaluated, as its base does.
Where the request's `resolved_blend` is below 1 (the few-shot recipe's from the starter), the
last checkpoint is blended with the base (`policy.smolvla.blend`) into `OUT/blended`, the run's
policy: what `eval --policy OUT`, the Policy list and a finetune from OUT load.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from policy.data.store import copy_dataset, held
from policy.features import IMAGE_PREFIX
from policy.net import hub_offline
from policy.runtime.controller import AsyncConfig
from policy.smolvla.blend import blend_checkpoints
from policy.smolvla.checkpoint import (
    BASE_CAMERA_ALIASES,
    BLENDED,
    check_features,
    is_hub_id,
    read_async_settings,
    read_config,
    read_noise_scale,
    write_async_card,
)
from policy.smolvla.offline import DEFAULT_CACHE, POLICY_SETTINGS
from policy.train.args import SCRATCH_BASES, base_args, base_checkpoint, check_trained_stats
from policy.train.data import (
    FinetuneError,
    NoEpisodesError,
    check_chunk,
    check_datasets,
    merge_datasets,
    repair_last_link,
)
from policy.train.lock import FinetuneBusy, FinetuneLock, finetune_running, signal_group
from policy.train.norm import base_stats, use_base_stats
from policy.train.request import FinetuneRequest, backbone_args, eval_args
from policy.train.trainer import exact_step, parse_eval, parse_step, trainer_command

STATES: Final = ("idle", "preparing", "running", "done", "failed", "cancelled")


@dataclass(frozen=True)
class FinetuneProgress:
    """A snapshot of a job; times [s]."""

    state: str  # one of STATES
    step: int
    total: int
    loss: tuple[tuple[int, float], ...]  # (step, loss) points, in order
    eta_s: float | None  # None until two steps are seen
    elapsed_s: float
    log_tail: tuple[str, ...]
    checkpoint: Path | None  # newest complete pretrained_model dir, once there is one
    error: str | None = None
    success: tuple[tuple[int, float], ...] = ()  # (step, in-sim success rate 0..1) points
    evaluating: bool = False  # lerobot-train is running its sim evaluation now

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed", "cancelled")


@dataclass
class _Live:
    state: str = "idle"
    step: int = 0
    loss: list[tuple[int, float]] = field(default_factory=list)
    first: tuple[int, float] | None = None  # (step, wall time) of the first step seen
    last: tuple[int, float] | None = None
    error: str | None = None
    checkpoint: Path | None = None
    success: list[tuple[int, float]] = field(default_factory=list)
    eval_step: int | None = None  # the step an evaluation started at, until its result


class FinetuneJob:
    """One finetune; `start()` returns at once, the training runs in the background."""

    def __init__(self, request: FinetuneRequest, lock_path: str | Path | None = None) -> None:
        self.request = request
        self.lock_path = Path(lock_path or DEFAULT_CACHE / "finetune.lock")
        self._lock = FinetuneLock(self.lock_path)
        self.merged_root = request.out_dir.with_name(request.out_dir.name + ".dataset")
        self._live = _Live()
        self._tail: deque[str] = deque(maxlen=40)
        self._mutex = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self.command: list[str] | None = None  # the lerobot-train command line, once launched
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        #: The async settings the base's card recommends; its checkpoints inherit them.
        self.base_async: AsyncConfig | None = None
        #: The flow-matching noise scale the base's card recommends; inherited the same way.
        self.base_noise: float | None = None
        self.base_ckpt: Path | None = None  # a checkpoint base's local dir, once resolved

    # ---- control ------------------------------------------------------------------------
    def start(self) -> None:
        """Check, lock and launch; raises `NoEpisodesError`, `FinetuneBusy`, `FinetuneError`
        or `CheckpointMismatch` before anything runs."""
        req = self.request
        if self._thread is not None:
            raise FinetuneError("this job was already started")
        infos = check_datasets(req.datasets)
        if req.out_dir.exists():
            raise FinetuneError(f"{req.out_dir} exists; choose a new --out dir")
        if self.merged_root.exists():
            raise FinetuneError(f"{self.merged_root} exists; choose a new --out dir")
        rename: dict[str, str] = {}
        if req.policy in SCRATCH_BASES:
            check_chunk(infos, int(POLICY_SETTINGS[req.policy]["chunk_size"]))
        if is_hub_id(req.policy):
            if hub_offline():
                raise FinetuneError(
                    f"base {req.policy!r} is on the Hugging Face hub, but HF_HUB_OFFLINE is set; "
                    "use 'tiny' or a local checkpoint"
                )
            from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

            check_chunk(infos, SmolVLAConfig().chunk_size)  # the hub base's, lerobot's default
            rename = {
                IMAGE_PREFIX + c: IMAGE_PREFIX + a
                for c, a in BASE_CAMERA_ALIASES.items()
                if c in infos[0].cameras
            }
        elif req.policy not in SCRATCH_BASES:
            base = self.base_ckpt = base_checkpoint(req.policy, req.cache_dir)
            config = read_config(base)
            mapping = check_features(config, infos[0].cameras)
            check_chunk(infos, int(config.get("chunk_size", 50)))
            self.base_async = read_async_settings(base)
            self.base_noise = read_noise_scale(base)
            if req.resolved_norm_stats == "base":
                base_stats(base)  # StatsMismatch now, not after the snapshot
            rename = {IMAGE_PREFIX + c: k for c, k in mapping.items() if k != IMAGE_PREFIX + c}
        self._lock.acquire(f"pid {os.getpid()}, out {req.out_dir}")
        try:
            args = base_args(req.policy, req.device, req.cache_dir)
        except Exception:
            self._lock.release()
            raise
        if req.resolved_lr is not None:  # after the base's own (the last value wins)
            args.append(f"--policy.optimizer_lr={req.resolved_lr:g}")
        args += backbone_args(req.train_backbone)
        if rename:
            args.append(f"--rename_map={json.dumps(rename)}")
        self._t0 = time.monotonic()
        self._set(state="preparing")
        self._thread = threading.Thread(
            target=self._run, args=(infos, args), name="finetune", daemon=True
        )
        self._thread.start()

    def cancel(self, timeout_s: float = 20.0) -> FinetuneProgress:
        """Stop the training (SIGTERM to its process group, SIGKILL after `timeout_s` [s])."""
        self._cancel.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            signal_group(proc, 15)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                signal_group(proc, 9)
        return self.wait(timeout_s + 10.0)

    def wait(self, timeout_s: float | None = None) -> FinetuneProgress:
        """Block until the job ends (or `timeout_s` [s]); returns the latest snapshot."""
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.progress()

    def progress(self) -> FinetuneProgress:
        with self._mutex:
            live = self._live
            eta = None
            if live.first and live.last and live.last[0] > live.first[0]:
                rate = (live.last[1] - live.first[1]) / (live.last[0] - live.first[0])  # [s/step]
                eta = max(0.0, (self.request.steps - live.step) * rate)
            if live.state == "done":
                eta = 0.0
            return FinetuneProgress(
                state=live.state,
                step=live.step,
                total=self.request.steps,
                loss=tuple(live.loss),
                eta_s=eta,
                elapsed_s=(time.monotonic() - self._t0) if self._t0 else 0.0,
                log_tail=tuple(self._tail),
                checkpoint=live.checkpoint,
                error=live.error,
                success=tuple(live.success),
                evaluating=live.eval_step is not None,
            )

    # ---- internals ----------------------------------------------------------------------
    def _set(self, **kw: object) -> None:
        with self._mutex:
            for k, v in kw.items():
                setattr(self._live, k, v)

    def _run(self, infos: list, args: list[str]) -> None:
        req = self.request
        try:
            with held(req.datasets):  # a save in progress finishes first; later ones wait
                infos = check_datasets(req.datasets)
                if len(infos) == 1:
                    root = copy_dataset(infos[0].root, self.merged_root)
                else:
                    root = merge_datasets(infos, self.merged_root)
            if req.resolved_norm_stats == "base" and self.base_ckpt is not None:
                use_base_stats(self.base_ckpt, root)  # the snapshot's stats, never the user's
                self._tail.append(f"normalising with the base's stats ({req.policy})")
            if self._cancel.is_set():
                self._set(state="cancelled")
                return
            cmd = [
                *trainer_command(req.num_processes, req.device),
                *args,
                *eval_args(req),
                *req.extra_args,
                f"--dataset.repo_id=local/{root.name}",
                f"--dataset.root={root}",
                "--dataset.video_backend=pyav",
                f"--output_dir={req.out_dir}",
                f"--steps={req.steps}",
                f"--batch_size={req.batch_size}",
                "--num_workers=0",
                f"--save_freq={req.checkpoint_every}",
                f"--log_freq={req.log_freq}",
                "--wandb.enable=false",
            ]
            self.command = cmd
            self._tail.append("$ " + " ".join(cmd))
            code = self._train(cmd)
            ckpt = repair_last_link(req.out_dir)
            if self.base_async is not None or self.base_noise is not None:
                for saved in sorted(req.out_dir.glob("checkpoints/*/pretrained_model")):
                    write_async_card(
                        saved, self.base_async, f"finetuned from {req.policy}", self.base_noise
                    )
            self._set(checkpoint=ckpt)
            if self._cancel.is_set():
                self._set(state="cancelled")
            elif code != 0:
                self._set(state="failed", error=f"lerobot-train exited with code {code}")
            elif ckpt is None:
                self._set(state="failed", error=f"no checkpoint was saved under {req.out_dir}")
            else:
                check_trained_stats(ckpt, root)
                if req.resolved_blend < 1.0 and self.base_ckpt is not None:
                    share = req.resolved_blend
                    blended = blend_checkpoints(self.base_ckpt, ckpt, share, req.out_dir / BLENDED)
                    self._tail.append(
                        f"blended {share:g} of the finetune with {1 - share:g} of {req.policy}: "
                        f"{blended}"
                    )
                    self._set(checkpoint=blended)
                self._set(state="done", step=req.steps)
        except Exception as e:  # reported in the snapshot, never swallowed
            self._set(state="failed", error=f"{type(e).__name__}: {e}")
            self._tail.append(f"error: {type(e).__name__}: {e}")
        finally:
            self._lock.release()

    def _train(self, cmd: list[str]) -> int:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_DATASETS_OFFLINE": "1"}
        if not is_hub_id(self.request.policy):
            env["HF_HUB_OFFLINE"] = "1"
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env=env,
            start_new_session=True,  # its own process group, for cancel
        )
        self._proc = proc
        if self._cancel.is_set():  # cancelled while preparing
            signal_group(proc, 15)
        self._set(state="running")
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip().split("\r")[-1]  # keep the last of tqdm's redraws
            self._tail.append(line)
            evaluated = parse_eval(line)
            if evaluated is not None:
                with self._mutex:
                    live = self._live
                    if evaluated[0] == "start":
                        live.eval_step = int(evaluated[1])
                    elif live.eval_step is not None:
                        live.success.append((live.eval_step, float(evaluated[1])))
                        live.eval_step = None
            parsed = parse_step(line)
            if parsed is not None:
                now = time.monotonic()
                with self._mutex:
                    live = self._live
                    previous = live.loss[-1][0] if live.loss else None
                    live.step = exact_step(parsed[0], previous, self.request.log_freq)
                    live.loss.append((live.step, parsed[1]))
                    live.first = live.first or (parsed[0], now)
                    live.last = (parsed[0], now)
        return proc.wait()


__all__ = [
    "STATES",
    "FinetuneBusy",
    "FinetuneError",
    "FinetuneJob",
    "FinetuneProgress",
    "FinetuneRequest",
    "NoEpisodesError",
    "backbone_args",
    "eval_args",
    "finetune_running",
    "parse_eval",
    "parse_step",
    "trainer_command",
]
