"""`smolvla-playground blend`: a finetune's weights blended with its base's (WiSE-FT).

Every weight of the new checkpoint is `(1 - share) * base + share * finetune`, in seconds and
without training (`policy.smolvla.blend`). `finetune` from the starter already writes one at the
few-shot recipe's share (`OUT/blended`); this writes others, from the run's finetune. Measured on
held-out layouts (benchmarks/README.md, "Learning, twenty-third session"): at 0.75 a few-shot
finetune gives back what it cost a task the starter already does and keeps what it taught; at
0.5 it keeps more of the starter's other tasks and less of the new one. Score the result with
`eval --policy OUT` before using it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.errors import CliError
from policy.train.recipe import FEW_SHOT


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
        "--share",
        type=float,
        default=FEW_SHOT.blend,
        help="the finetune's share, 0 (the base) to 1 (the finetune) (default "
        f"{FEW_SHOT.blend:g}, the few-shot recipe's)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="the new checkpoint")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policy.smolvla.blend import blend_checkpoints, check_share
    from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch
    from policy.smolvla.starter import starter_checkpoint

    try:
        check_share(args.share)  # before the starter copy is built
        base = starter_checkpoint() if args.base == "starter" else args.base
        out = blend_checkpoints(base, args.policy, args.share, args.out)
    except (CheckpointError, CheckpointMismatch, ValueError) as e:
        raise CliError(str(e)) from None
    print(f"wrote {out} ({args.share:g} of the finetune, {1 - args.share:g} of {args.base})")
    print(f"score it: smolvla-playground eval --policy {out} --task TASK --episodes 50")
    return 0
