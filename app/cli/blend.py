"""`smolvla-playground blend`: a finetune's weights blended with its base's (WiSE-FT).

Every weight of the new checkpoint is `(1 - alpha) * base + alpha * finetune`, in seconds and
without training (`policy.smolvla.blend`). Measured on held-out layouts (benchmarks/README.md,
"Learning, twenty-third session"): after a few-shot finetune on a task the starter already does,
alpha 0.5 gives back most of what the finetune cost it; on a task it never did, the finetune
alone is better. Score the result with `eval --policy OUT` before using it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "blend",
        help="blend a finetune's weights with its base's (no training)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--policy", required=True, metavar="PATH", help="the finetune: its run or checkpoint dir"
    )
    p.add_argument(
        "--base",
        default="starter",
        help="what it was finetuned from: starter | checkpoint PATH (default starter)",
    )
    p.add_argument(
        "--alpha",
        type=float,
        default=0.5,
        help="the finetune's share, 0 (the base) to 1 (the finetune) (default 0.5)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="the new checkpoint")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policy.smolvla.blend import blend_checkpoints, check_alpha
    from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch
    from policy.smolvla.starter import starter_checkpoint

    try:
        check_alpha(args.alpha)  # before the starter copy is built
        base = starter_checkpoint() if args.base == "starter" else args.base
        out = blend_checkpoints(base, args.policy, args.alpha, args.out)
    except (CheckpointError, CheckpointMismatch, ValueError) as e:
        raise CliError(str(e)) from None
    print(f"wrote {out} ({args.alpha:g} of the finetune, {1 - args.alpha:g} of {args.base})")
    print(f"score it: smolvla-playground eval --policy {out} --task TASK --episodes 50")
    return 0
