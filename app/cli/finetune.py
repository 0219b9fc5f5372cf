"""`smolvla-playground finetune`: train SmolVLA on recorded demos with lerobot's trainer.

The training runs in a `lerobot-train` subprocess (`policy.train.job.FinetuneJob`, the same
code path as the UI panel), offline unless the base is a Hub id. Progress (step, loss, ETA)
goes to a bar on stderr; Ctrl+C cancels and keeps the checkpoints saved so far. The newest
checkpoint is `OUT/checkpoints/last/pretrained_model`; from the starter, the few-shot recipe
blends it with the starter's weights (`--blend`) into `OUT/blended/pretrained_model`, the run's
policy. `eval --policy OUT` runs the run's policy.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from app.errors import CliError
from policy.train.recipe import DEFAULT, FEW_SHOT, PRETRAINED, SMALL, recipe_for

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
        "--policy",
        default="starter",
        help="base: starter (shipped, few-shot: the loop that works) | tiny | small (from "
        "scratch) | checkpoint PATH | Hub id (default starter)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"optimizer steps (default: the base's recipe, {DEFAULT.steps} for tiny, "
        f"{SMALL.steps} for small, {FEW_SHOT.steps} for starter, {PRETRAINED.steps} for a "
        "pretrain output)",
    )
    p.add_argument("--batch-size", type=int, default=None, help=f"(default {DEFAULT.batch_size})")
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help=f"peak learning rate (default: the base's recipe, {FEW_SHOT.lr:g} for starter; a "
        "checkpoint PATH keeps the one it had)",
    )
    p.add_argument(
        "--train-backbone",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="train the VLM (vision encoder and SmolLM layers) too, or freeze it (default: the "
        "base's own)",
    )
    p.add_argument(
        "--norm-stats",
        choices=("base", "demos"),
        default=None,
        help="normalise state and action with the base checkpoint's stats, or with the demos' "
        "(lerobot's own choice; default: base for the starter or a finetuned PATH, demos "
        "from scratch, the Hub or a pretrain output)",
    )
    p.add_argument(
        "--blend",
        type=float,
        default=None,
        metavar="SHARE",
        help="the finetune's share of the run's policy, the rest the base's weights (OUT/blended; "
        f"1: none; default {FEW_SHOT.blend:g} for starter, else 1)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="new run directory")
    p.add_argument("--save-freq", type=int, default=0, help="steps between checkpoints (0: ~4)")
    p.add_argument(
        "--device", default=None, help="torch device (default: cuda when available, else cpu)"
    )
    p.add_argument(
        "--num-processes",
        type=int,
        default=None,
        metavar="N",
        help="run lerobot-train under `accelerate launch` with N processes (one per GPU)",
    )
    p.add_argument(
        "--eval-freq",
        type=int,
        default=0,
        metavar="N",
        help="every N steps, lerobot-train evaluates the policy in our sim (0: never)",
    )
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    p.add_argument(
        "--eval-task", default=None, help="task spec to evaluate (default: the demos' task)"
    )
    p.set_defaults(func=run)


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _demo_task(datasets: list[Path]) -> str:
    """The task spec the first dataset's first instruction asks for, e.g. `pick_place(red)`."""
    from policy.data.store import list_datasets
    from policy.expert.instructions import InstructionError, parse_instruction

    root = datasets[0]
    found = [d for d in list_datasets(root.parent) if d.name == root.name]
    tasks = found[0].tasks if found else ()
    for text in tasks:
        try:
            return str(parse_instruction(text))
        except InstructionError:
            continue
    raise CliError(
        f"cannot tell which task {root} demonstrates ({list(tasks)[:3]}); give --eval-task"
    )


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch
    from policy.train.job import FinetuneError, FinetuneJob, FinetuneRequest

    task = args.eval_task or (_demo_task(args.dataset) if args.eval_freq else None)
    recipe = recipe_for(args.policy)
    args.steps = recipe.steps if args.steps is None else args.steps
    args.batch_size = recipe.batch_size if args.batch_size is None else args.batch_size
    try:
        request = FinetuneRequest(
            datasets=tuple(args.dataset),
            policy=args.policy,
            steps=args.steps,
            batch_size=args.batch_size,
            out_dir=args.out,
            lr=args.lr,
            train_backbone=args.train_backbone,
            norm_stats=args.norm_stats,
            blend=args.blend,
            save_freq=args.save_freq,
            device=args.device or _default_device(),
            num_processes=args.num_processes,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            eval_task=task,
        )
        job = FinetuneJob(request)
        job.start()
    except (FinetuneError, CheckpointError, CheckpointMismatch) as e:
        raise CliError(str(e)) from None
    wall = recipe.expected_wall_s(args.steps, args.batch_size)
    print(f"expected wall time on a quiet 2-core CPU: about {wall / 60:.0f} min", file=sys.stderr)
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
    for step, rate in p.success:
        print(f"in-sim success at step {step}: {rate:.0%} ({args.eval_episodes} episodes)")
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
    if p.success:
        post["success"] = f"{p.success[-1][1]:.0%}@{p.success[-1][0]}"
    if p.evaluating:
        post["state"] = "evaluating in the sim"
    bar.set_postfix(post)
    bar.refresh()
