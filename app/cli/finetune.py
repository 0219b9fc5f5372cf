"""`smolvla-playground finetune`: train SmolVLA on recorded demos with lerobot's trainer.

The training runs in a `lerobot-train` subprocess (`policy.train.job.FinetuneJob`, the same
code path as the UI panel), offline unless the base is a Hub id. Progress (step, loss, ETA)
goes to a bar on stderr; Ctrl+C cancels and keeps the checkpoints saved so far. The newest
checkpoint is `OUT/checkpoints/last/pretrained_model`; `eval --policy OUT` runs it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from app.errors import CliError

if TYPE_CHECKING:
    from tqdm import tqdm

    from policy.train.job import FinetuneProgress


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "finetune",
        help="finetune SmolVLA on recorded datasets (lerobot-train in a subprocess)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--dataset",
        type=Path,
        action="append",
        required=True,
        metavar="DIR",
        help="a recorded dataset dir; repeat to train on several (merged first)",
    )
    p.add_argument(
        "--policy", default="tiny", help="base: tiny | checkpoint PATH | Hub id (default tiny)"
    )
    p.add_argument("--steps", type=int, default=200, help="optimizer steps (default 200)")
    p.add_argument("--batch-size", type=int, default=8, help="batch size (default 8)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="new run directory")
    p.add_argument("--save-freq", type=int, default=0, help="steps between checkpoints (0: ~4)")
    p.add_argument("--device", default="cpu", help="torch device for training (default cpu)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch
    from policy.train.job import FinetuneError, FinetuneJob, FinetuneRequest

    try:
        request = FinetuneRequest(
            datasets=tuple(args.dataset),
            policy=args.policy,
            steps=args.steps,
            batch_size=args.batch_size,
            out_dir=args.out,
            save_freq=args.save_freq,
            device=args.device,
        )
        job = FinetuneJob(request)
        job.start()
    except (FinetuneError, CheckpointError, CheckpointMismatch) as e:
        raise CliError(str(e)) from None
    bar = tqdm(total=args.steps, desc="finetune", unit="step", file=sys.stderr)
    try:
        while not (p := job.progress()).finished:
            _update(bar, p)
            time.sleep(0.5)
    except KeyboardInterrupt:
        bar.set_description("cancelling")
        p = job.cancel()
    _update(bar, p)
    bar.close()
    if p.state == "done":
        print(f"done: {p.step} steps, final loss {p.loss[-1][1] if p.loss else float('nan'):.4f}")
        print(f"checkpoint: {p.checkpoint}")
        print(f"next: smolvla-playground eval --policy {args.out} --task TASK")
        return 0
    print("\n".join(p.log_tail[-20:]), file=sys.stderr)
    if p.state == "cancelled":
        kept = p.checkpoint or "none saved yet"
        print(f"cancelled at step {p.step}; newest checkpoint kept: {kept}", file=sys.stderr)
        return 130
    raise CliError(f"finetune failed: {p.error}")


def _update(bar: tqdm, p: FinetuneProgress) -> None:
    """Show `p` on the bar: step, loss, ETA [s]."""
    bar.n = p.step
    post = {"state": p.state}
    if p.loss:
        post["loss"] = f"{p.loss[-1][1]:.4f}"
    if p.eta_s is not None:
        post["eta"] = f"{p.eta_s:.0f}s"
    bar.set_postfix(post)
    bar.refresh()
