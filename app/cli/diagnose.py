"""`smolvla-playground diagnose`: a policy on recorded frames, open loop (predicted against
recorded actions per joint, a PNG and one normalised error). Look here first when a trained
policy fails in the sim: a large error on its own training data means units, camera mapping,
normalisation or the state/action alignment are off, not the policy's skill.

With `--task SPEC` instead of `--dataset`, it checks in the sim whether the policy looks at the
scene: its first chunk against the scripted expert's over `--layouts` seeded layouts
(`app.runtime.sensitivity`; a spread near 0 means it heads for one place whatever the layout)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.errors import CliError
from app.runtime.policies import INFERENCE_HELP


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diagnose",
        help="a policy on recorded frames: predicted vs recorded actions (PNG + error)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--policy", required=True, help="tiny | checkpoint PATH | Hub id")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--dataset", type=Path, metavar="DIR", help="recorded dataset")
    what.add_argument(
        "--task", metavar="SPEC", help="in the sim: does the first chunk follow the layout?"
    )
    p.add_argument("--layouts", type=int, default=16, help="with --task: seeded layouts (16)")
    p.add_argument("--seed", type=int, default=5000, help="with --task: first layout seed (5000)")
    p.add_argument(
        "--episode", type=int, action="append", metavar="N", help="episode to check (repeat)"
    )
    p.add_argument("--stride", type=int, default=5, help="every Nth frame (default 5)")
    p.add_argument("--max-frames", type=int, default=300, help="at most this many (default 300)")
    p.add_argument(
        "--horizon",
        type=int,
        default=0,
        metavar="K",
        help="compare action K of each chunk with the action recorded K frames later (default "
        "0; 15-30 shows whether the chunk knows where the cube is)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("diagnose.png"), help="the plot (default diagnose.png)"
    )
    p.add_argument("--inference", default="fast", metavar="NAME", help=INFERENCE_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.runtime.policies import load_policy
    from policy.train.diagnose import DiagnoseError, open_loop, plot
    from scenes.env import TabletopEnv

    if args.stride < 1 or args.max_frames < 1:
        raise CliError("--stride and --max-frames must be >= 1")
    if args.horizon < 0:
        raise CliError("--horizon must be >= 0 (frames)")
    if args.task is not None:
        return _layouts(args)
    if not (args.dataset / "meta" / "info.json").is_file():
        raise CliError(f"{args.dataset} is not a LeRobot dataset (no meta/info.json)")
    env = TabletopEnv()
    policy = load_policy(
        args.policy,
        env.model,
        inference=args.inference,
        wait=True,
        say=lambda text: print(text, file=sys.stderr, flush=True),
    )
    bar = tqdm(total=0, desc="diagnose", unit="frame", file=sys.stderr)

    def step(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        result = open_loop(
            policy,
            args.dataset,
            episodes=args.episode,
            stride=args.stride,
            max_frames=args.max_frames,
            horizon=args.horizon,
            on_frame=step,
        )
    except DiagnoseError as e:
        raise CliError(str(e)) from None
    finally:
        bar.close()
    out = plot(result, args.out)
    print(f"{'joint':<16} normalised error, {result.horizon} steps ahead")
    for name, err in zip(result.summary()["joint_error"], result.joint_error, strict=True):
        print(f"{name:<16} {err:6.3f}")
    print(f"{'mean':<16} {result.error:6.3f}  over {len(result.frame)} frames; plot: {out}")
    if args.json:
        print(json.dumps({**result.summary(), "plot": str(out)}))
    return 0


def _layouts(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.errors import task_and_episodes
    from app.runtime.policies import load_policy
    from app.runtime.sensitivity import layout_sensitivity
    from scenes.env import TabletopEnv

    if args.layouts < 3:
        raise CliError("--layouts must be at least 3")
    task = task_and_episodes(args.task, args.layouts)
    horizon = args.horizon or 30
    policy = load_policy(
        args.policy,
        TabletopEnv().model,
        inference=args.inference,
        wait=True,
        say=lambda text: print(text, file=sys.stderr, flush=True),
    )
    bar = tqdm(total=args.layouts, desc="layouts", unit="layout", file=sys.stderr)
    try:
        result = layout_sensitivity(
            policy,
            task,
            range(args.seed, args.seed + args.layouts),
            horizon,
            on_layout=lambda done, total: bar.update(done - bar.n),
        )
    except ValueError as e:
        raise CliError(str(e)) from None
    finally:
        bar.close()
    summary = result.summary()
    print(f"{'joint':<16} spread vs expert  correlation  (chunk step {horizon}, first tick)")
    for name in summary["spread"]:  # type: ignore[union-attr]
        sp = summary["spread"][name]  # type: ignore[index]
        r = summary["correlation"][name]  # type: ignore[index]
        if sp is None:
            print(f"{name:<16} {'-':>17}  {'-':>11}  (the expert holds it still)")
        else:
            print(f"{name:<16} {sp:17.2f}  {r:+11.2f}")
    arm = summary["mean_arm_spread"]
    verdict = "follows the layout" if arm >= 0.5 else "barely looks at the scene"
    print(f"pan/lift/elbow spread {arm:.2f} of the expert's over {args.layouts} layouts: "
          f"the first chunk {verdict}")  # fmt: skip
    if args.json:
        print(json.dumps(summary))
    return 0
