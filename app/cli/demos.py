"""`smolvla-playground demos`: the scripted expert writes a LeRobot v3 dataset of demonstrations.

Each episode runs headless (sim time) through the same step-locked rollout as `eval`; every
control tick records the sim state (`qpos`), the measured joints (`observation.state`) and the
commanded targets (`action`), in SO-100 units. Only successful episodes are kept; their camera
frames (`top`, `wrist`, 256x256) are rendered after the episode and encoded as video, with the
instruction as each frame's task. `--randomize` draws scene options per episode
(`scenes.randomize`). `--start recovery` begins each episode with the arm where a failing
policy ends up (above the bin or beside the cube, jaws shut on nothing:
`policy.expert.recovery`), so the dataset shows how to recover; mix it with home-start demos.
`--start policy` hands over from a policy (default the starter): it drives the arm for a
random `--handover` time first, at its card's async settings, and the recorded demo is the
expert's correction from wherever the policy left the arm and the cubes (DAgger's data: the
states the policy itself visits, labelled by the expert; only the expert's part is recorded).
`--speed 0.5` has the expert move at half its speed (`ExpertConfig.at_speed`): longer episodes,
more observations per move.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from tqdm import tqdm

from app.errors import CliError, task_and_episodes

if TYPE_CHECKING:
    from policy.types import Policy
    from scenes.env import TabletopEnv
    from scenes.ik import ArmIK
    from scenes.tasks import Task

#: [s] of sim time the policy drives before the expert takes over (`--start policy`): the
#: starter's misses happen on its way down to the cube, 1-3 s in.
HANDOVER_S: Final = (0.5, 4.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demos",
        help="generate expert demonstrations as a LeRobot v3 dataset",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--task", required=True, help="task name or spec, e.g. pick_place(green)")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes wanted")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    p.add_argument("--out", type=Path, required=True, help="dataset directory to create")
    p.add_argument("--resume", action="store_true", help="append to an existing dataset")
    p.add_argument("--randomize", action="store_true", help="domain randomisation per episode")
    p.add_argument(
        "--start",
        choices=("home", "recovery", "policy"),
        default="home",
        help="where the arm starts: home, a recovery start (after a missed grasp), or where "
        "--policy has driven it for --handover seconds",
    )
    p.add_argument(
        "--policy",
        default="starter",
        help="with --start policy: the policy that drives first (default starter)",
    )
    p.add_argument(
        "--handover",
        type=float,
        nargs=2,
        default=HANDOVER_S,
        metavar=("MIN", "MAX"),
        help="with --start policy: the policy drives for a time drawn uniformly in "
        f"[MIN, MAX] s of sim time (default {HANDOVER_S[0]:g} {HANDOVER_S[1]:g})",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="the expert's speed, a factor of its own (0.5: half as fast; default 1)",
    )
    p.add_argument("--max-attempts", type=int, default=None, help="default 2 x episodes")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> Any:
    from policy.data.writer import DatasetNameError, validate_name

    task = task_and_episodes(args.task, args.episodes)
    from policy.expert.scripted import ExpertConfig

    try:  # the range lives in `at_speed`; NaN fails there too
        args.expert_config = ExpertConfig().at_speed(args.speed)
    except ValueError as e:
        raise CliError(f"--speed: {e}") from None
    try:
        validate_name(args.out.name)
    except DatasetNameError as e:
        raise CliError(f"--out: {e}") from None
    low, high = args.handover
    if not (np.isfinite(low) and np.isfinite(high) and 0 < low <= high <= task.time_limit_s / 2):
        raise CliError(
            f"--handover: want 0 < MIN <= MAX <= {task.time_limit_s / 2:g} s (half the task's "
            f"time limit, the rest is the expert's), got {low:g} {high:g}"
        )
    if args.out.exists() and not args.resume:
        raise CliError(f"{args.out} already exists; pass --resume to append (never overwritten)")
    if args.resume and args.out.exists() and not (args.out / "meta" / "info.json").is_file():
        raise CliError(f"{args.out} exists but is not a LeRobot dataset; choose another --out")
    return task


def _recovery_start(
    env: TabletopEnv, *, color: str, rng: np.random.Generator, ik: ArmIK, out: list[str]
) -> None:
    """`run_episode`'s `on_reset`: the arm to a recovery start, its kind appended to `out`."""
    from policy.expert.recovery import place_arm_for_recovery

    out.append(place_arm_for_recovery(env, color, rng, ik))


def _policy_start(
    env: TabletopEnv,
    *,
    task: Task,
    policy: Policy,
    instruction: str,
    rng: np.random.Generator,
    handover: tuple[float, float],
    out: list[str],
) -> None:
    """`run_episode`'s `on_reset`: `policy` drives for a time drawn from `handover` [s];
    appends "policy" to `out`, or "solved" if the policy finished the task itself."""
    from app.runtime.rollout import drive_policy
    from policy.runtime.controller import AsyncConfig, recommended_async
    from scenes.tabletop import CONTROL_HZ

    settings = recommended_async(policy) or AsyncConfig()
    ticks = round(float(rng.uniform(*handover)) * CONTROL_HZ)
    solved = drive_policy(
        env, task, policy, ticks=ticks, instruction=instruction,
        threshold=settings.threshold, aggregate=settings.aggregate,
    )  # fmt: skip
    out.append("solved" if solved else "policy")


def _load_driver(args: argparse.Namespace, env: TabletopEnv) -> Policy | None:
    """The policy of `--start policy` (lerobot's stock inference), else None."""
    if args.start != "policy":
        return None
    from app.runtime.policies import load_policy

    driver = load_policy(args.policy, env.model, inference="stock")
    if getattr(driver, "needs_cubes", False):
        raise CliError(f"--start policy wants a learned policy, not {args.policy!r}")
    return driver


def run(args: argparse.Namespace) -> int:
    task = _check(args)
    from policy.runtime.threads import torch_threads

    with torch_threads(1):  # a driving policy's outcomes depend on the thread count
        return _run(args, task)


def _run(args: argparse.Namespace, task: Task) -> int:
    from app.runtime.rollout import TickLog, run_episode
    from policy.data.writer import DatasetWriter
    from policy.expert.scripted import ScriptedExpert
    from scenes.env import TabletopEnv
    from scenes.randomize import random_options

    out: Path = args.out
    attempts = args.max_attempts or 2 * args.episodes
    kept, tried, failed_seeds = 0, 0, []
    start_kinds: list[str] = []  # the recovery start of each kept episode
    sim_s = render_s = encode_s = 0.0
    t0 = time.perf_counter()
    config = args.expert_config
    env = TabletopEnv()
    expert = ScriptedExpert(env.model, config)
    driver = _load_driver(args, env)  # before anything is written: a bad policy writes nothing
    writer = DatasetWriter(out.parent, out.name)
    solved_seeds: list[int] = []  # `--start policy`: the policy finished before the handover
    bar = tqdm(total=args.episodes, desc=f"demos {task.spec}", unit="ep", file=sys.stderr)
    while kept < args.episodes and tried < attempts:
        seed = args.seed + tried
        tried += 1
        if args.randomize:
            env = TabletopEnv(random_options(np.random.default_rng(10_000 + seed)))
            expert = ScriptedExpert(env.model, config)
        record = TickLog()
        instruction = task.instructions()[seed % len(task.instructions())]
        starts: list[str] = []
        hook = None
        if args.start == "recovery":  # its own random stream: the layout stays the seed's
            rng = np.random.default_rng([seed, 7])
            hook = partial(_recovery_start, color=task.colors[0], rng=rng, ik=expert.ik, out=starts)
        elif driver is not None:
            rng = np.random.default_rng([seed, 11])
            hook = partial(
                _policy_start, task=task, policy=driver, instruction=instruction, rng=rng,
                handover=tuple(args.handover), out=starts,
            )  # fmt: skip
        t_sim = time.perf_counter()
        result = run_episode(
            env, task, expert, seed=seed, instruction=instruction, on_tick=record, on_reset=hook
        )
        sim_s += time.perf_counter() - t_sim
        if starts == ["solved"]:  # nothing for the expert to show
            solved_seeds.append(seed)
            continue
        if not result.success:
            failed_seeds.append(seed)
            bar.set_postfix(kept=kept, failed=len(failed_seeds))
            continue
        timing = writer.write_episode_from_qpos(
            np.array(record.qpos),
            np.array(record.states, np.float32),
            np.array(record.actions, np.float32),
            instruction,
            model=env.model,
        )
        render_s += timing.render_s
        encode_s += timing.encode_s
        start_kinds.extend(starts)
        kept += 1
        bar.update(1)
        bar.set_postfix(kept=kept, failed=len(failed_seeds))
    bar.close()
    wall = time.perf_counter() - t0
    summary = {
        "task": str(task.spec),
        "dataset": str(out),
        "episodes_kept": kept,
        "episodes_tried": tried,
        "failed_seeds": failed_seeds,
        "dataset_episodes": writer.num_episodes,
        "randomize": args.randomize,
        "start": args.start,
        "speed": args.speed,
        "recovery_starts": {k: start_kinds.count(k) for k in sorted(set(start_kinds))},
        "policy": args.policy if driver is not None else None,
        "handover_s": list(args.handover) if driver is not None else None,
        "solved_by_policy_seeds": solved_seeds,
        "wall_s": round(wall, 2),
        "sim_wall_s": round(sim_s, 2),
        "render_s": round(render_s, 2),
        "encode_s": round(encode_s, 2),
        "episodes_per_min": round(60 * kept / wall, 2) if wall else None,
    }
    solved = f", {len(solved_seeds)} solved by {args.policy} before the handover" if driver else ""
    print(
        f"kept {kept} of {tried} episodes ({len(failed_seeds)} failed and were dropped{solved}); "
        f"{out} now holds {writer.num_episodes} episodes; {wall:.1f} s"
    )
    if args.json:
        print(json.dumps(summary))
    if kept < args.episodes:
        print(f"error: only {kept} successful episodes in {tried} attempts", file=sys.stderr)
        return 1
    return 0
