"""`smolvla-playground eval`: headless, deterministic evaluation of a policy on a task.

Episodes run step-locked in sim time (`app.runtime.rollout.run_episode`), so the numbers depend on
the seed and the settings only, never on the machine. Episode i uses seed `--seed + i`. Prints one
row per episode and a summary; `--json` adds one JSON object as the last line of stdout. A
progress bar goes to stderr. Times are sim seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import CliError, task_and_episodes
from app.runtime.policies import INFERENCE_HELP

#: Frame rates `--video-fps` accepts: divisors of the 30 Hz control rate [1/s].
VIDEO_FPS = (30, 15, 10, 6, 5, 3, 2, 1)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a policy headless: success rate and time to success",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--policy", default="scripted", help="policy to run (default: scripted)")
    p.add_argument("--task", required=True, help="task name or spec, e.g. sort, stack(red,blue)")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    p.add_argument("--instruction", help="text given to the policy instead of the task's own")
    p.add_argument("--video", type=Path, metavar="DIR", help="write top-camera MP4s to DIR")
    p.add_argument("--video-fps", type=int, default=30, choices=VIDEO_FPS, help="default 30")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.add_argument("--latency", type=float, default=0.0, help="compute latency [s] (default 0)")
    p.add_argument(
        "--threshold",
        type=float,
        help="request when queue/H <= G; 0 = sync (default: the policy's card, else 0.7)",
    )
    p.add_argument(
        "--aggregate",
        help="overlap aggregate function (default: the policy's card, else weighted_average)",
    )
    p.add_argument(
        "--noise-scale",
        type=float,
        metavar="S",
        help="SmolVLA: scale of the flow-matching noise each chunk starts from, 0..1 (0: "
        "deterministic chunks; default: the policy's card, else 1, lerobot's sampling)",
    )
    p.add_argument("--inference", default="fast", metavar="NAME", help=INFERENCE_HELP)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: outcomes depend on the count, and one is what the "
        "README's figures were measured at; 0: one per core)",
    )
    p.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> Any:
    """Validate everything before any episode runs; returns the task. Raises `CliError`."""
    from policy.runtime.queue import UnknownAggregateError, get_aggregate

    task = task_and_episodes(args.task, args.episodes)
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        raise CliError(f"--threshold G must be in [0, 1] (0 = synchronous), got {args.threshold}")
    if not (args.latency >= 0.0 and math.isfinite(args.latency)):
        raise CliError(f"--latency must be >= 0 seconds, got {args.latency}")
    if args.threads < 0:
        raise CliError(f"--threads must be >= 0 (0: one per core), got {args.threads}")
    if args.noise_scale is not None:
        from policy.smolvla.checkpoint import check_noise_scale

        try:
            check_noise_scale(args.noise_scale, "--noise-scale")
        except ValueError as e:
            raise CliError(str(e)) from None
    if args.aggregate is not None:
        try:
            get_aggregate(args.aggregate)
        except UnknownAggregateError as e:
            raise CliError(str(e)) from None
    if args.instruction is not None and args.policy == "scripted":
        from policy.expert.instructions import InstructionError, parse_instruction

        try:
            asked = parse_instruction(args.instruction)
        except InstructionError as e:
            raise CliError(f"cannot act on --instruction {args.instruction!r}: {e}") from None
        if asked != task.spec:
            raise CliError(
                f"--instruction {args.instruction!r} asks for {asked}, but --task is {task.spec}"
            )
    if args.video is not None:
        if args.video.exists() and not args.video.is_dir():
            raise CliError(f"--video {args.video} exists and is not a directory")
        for i in range(args.episodes):
            f = _video_path(args.video, args.seed + i)
            if f.exists():
                raise CliError(f"{f} exists; choose another --video DIR (nothing is overwritten)")
    return task


def _resolve_async(args: argparse.Namespace, policy: Any) -> None:
    """Fill `--threshold` / `--aggregate` left out with the policy's own card's settings
    (`recommended_async`; the starter's), else the controller's defaults. `args.async_from`
    says, per setting, what decided: "flag", "card" or "default"."""
    from policy.runtime.controller import AsyncConfig, recommended_async

    card = recommended_async(policy)
    base = card or AsyncConfig()
    fallback = "card" if card is not None else "default"
    args.async_from = {
        "threshold": fallback if args.threshold is None else "flag",
        "aggregate": fallback if args.aggregate is None else "flag",
    }
    if args.threshold is None:
        args.threshold = base.threshold
    if args.aggregate is None:
        args.aggregate = base.aggregate


def _resolve_noise(args: argparse.Namespace, policy: Any) -> None:
    """Set a SmolVLA policy's noise scale from `--noise-scale`, else keep its card's (or 1);
    `args.noise_scale` / `args.noise_from` ("flag", "card", "default") say which. A policy
    without flow-matching noise (the scripted expert) refuses the flag."""
    card_scale = getattr(policy, "noise_scale", None)
    if card_scale is None:
        if args.noise_scale is not None:
            raise CliError(f"--noise-scale applies to a SmolVLA policy, not {args.policy!r}")
        args.noise_from = None
        return
    if args.noise_scale is None:
        args.noise_scale = float(card_scale)
        args.noise_from = "card" if getattr(policy, "noise_from_card", False) else "default"
    else:
        policy.noise_scale = args.noise_scale
        args.noise_from = "flag"


def _video_path(directory: Path, seed: int) -> Path:
    return directory / f"episode_seed{seed:04d}.mp4"


def run(args: argparse.Namespace) -> int:
    task = _check_args(args)
    from policy.runtime.threads import torch_threads

    with torch_threads(args.threads) as args.threads:
        return _run(args, task)


def _run(args: argparse.Namespace, task: Any) -> int:
    from tqdm import tqdm

    from app.runtime.policies import load_policy
    from app.runtime.rollout import EpisodeResult, run_episode
    from scenes.env import TabletopEnv
    from scenes.tabletop import CONTROL_HZ

    env = TabletopEnv()
    policy = load_policy(
        args.policy,
        env.model,
        inference=args.inference,
        wait=True,  # every episode runs the same path: results do not depend on timing
        say=lambda text: print(text, file=sys.stderr, flush=True),
    )
    _resolve_async(args, policy)
    _resolve_noise(args, policy)
    if args.video is not None:
        args.video.mkdir(parents=True, exist_ok=True)
    stride = CONTROL_HZ // args.video_fps
    results: list[EpisodeResult] = []
    videos: list[str | None] = []
    wall = 0.0
    bar = tqdm(range(args.episodes), desc=f"eval {task.spec}", unit="ep", file=sys.stderr)
    for i in bar:
        seed = args.seed + i
        recorder = _QposRecorder(stride)
        t0 = time.perf_counter()
        r = run_episode(
            env,
            task,
            policy,
            seed=seed,
            instruction=args.instruction,
            latency_s=args.latency,
            threshold=args.threshold,
            aggregate=args.aggregate,
            on_tick=recorder if args.video is not None else None,
        )
        wall += time.perf_counter() - t0
        results.append(r)
        video = _write_video(args, env, seed, recorder.frames) if args.video else None
        videos.append(video)
        bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    bar.close()
    summary = _summary(args, task, results, videos)
    _print_table(summary)
    sim = sum(r.time_s for r in results)
    print(f"sim {sim:.1f} s in {wall:.1f} s wall: {sim / max(wall, 1e-9):.0f}x real time"
          + (" (rollouts only; video rendering excluded)" if args.video else ""),
          file=sys.stderr)  # fmt: skip
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    return 0


class _QposRecorder:
    """`on_tick` hook keeping the full `qpos` (nq,) of every `stride`-th control tick."""

    def __init__(self, stride: int) -> None:
        self.stride = stride
        self.frames: list[np.ndarray] = []

    def __call__(self, env: Any, _action: object, _obs: object) -> None:
        if env.tick % self.stride == 0:
            self.frames.append(env.data.qpos.copy())


def _write_video(args: argparse.Namespace, env: Any, seed: int, frames: list) -> str:
    from app.runtime.video import write_mp4
    from scenes.render import RenderUnavailableError

    path = _video_path(args.video, seed)
    try:
        write_mp4(path, env.model, frames, camera="top", fps=args.video_fps)
    except RenderUnavailableError as e:
        raise CliError(f"--video needs offscreen rendering: {e}") from None
    return str(path)


def _finite(x: float) -> float | None:
    """JSON has no NaN: an undefined mean is null."""
    return None if math.isnan(x) else float(x)


def _summary(args: argparse.Namespace, task: Any, results: list, videos: list) -> dict[str, Any]:
    ok = [r.time_s for r in results if r.success]
    lat = [r.mean_latency_s for r in results if not math.isnan(r.mean_latency_s)]
    lifts = [r.lifted for r in results if r.lifted is not None]
    grounding = None
    if len(task.colors) == 1:  # one instructed cube: did the policy pick up that one?
        right = sum(c == task.colors[0] for c in lifts)
        grounding = {"instructed": task.colors[0], "lifted": len(lifts), "right": right,
                     "wrong": len(lifts) - right}  # fmt: skip
    return {
        "task": str(task.spec),
        "policy": args.policy,
        "instruction": args.instruction or task.default_instruction,
        "episodes": len(results),
        "seed": args.seed,
        "latency_s": args.latency,
        "threshold": args.threshold,
        "aggregate": args.aggregate,
        "async_from": args.async_from,
        "noise_scale": args.noise_scale,
        "noise_from": args.noise_from,
        "torch_threads": args.threads,
        "successes": len(ok),
        "success_rate": len(ok) / len(results),
        "mean_time_to_success_s": _finite(float(np.mean(ok))) if ok else None,
        "idle_ticks": int(sum(r.idle_ticks for r in results)),
        "mean_latency_s": _finite(float(np.mean(lat))) if lat else None,
        "grounding": grounding,
        "cubes": len(task.colors),
        "mean_placed": float(np.mean([len(r.placed) for r in results])),
        "per_episode": [
            {
                "seed": r.seed,
                "success": r.success,
                "time_s": r.time_s,
                "ticks": r.ticks,
                "actions": r.actions,
                "idle_ticks": r.idle_ticks,
                "waiting_ticks": r.waiting_ticks,
                "chunks": r.chunks,
                "mean_latency_s": _finite(r.mean_latency_s),
                "errors": r.errors,
                "lifted": r.lifted,
                "placed": list(r.placed),
                "video": v,
            }
            for r, v in zip(results, videos, strict=True)
        ],
    }


def _print_table(s: dict[str, Any]) -> None:
    mode = "sync" if s["threshold"] == 0 else f"async g={s['threshold']:g}"
    src = s["async_from"]
    print(f"{s['task']} | policy {s['policy']} | {s['instruction']!r} | "
          f"latency {s['latency_s']:g} s, {mode} ({src['threshold']}), {s['aggregate']} "
          f"({src['aggregate']}), torch on {s['torch_threads']} thread"
          f"{'s' if s['torch_threads'] != 1 else ''}"
          + ("" if s["noise_scale"] is None else
             f", noise scale {s['noise_scale']:g} ({s['noise_from']})"))  # fmt: skip
    print(f"{'seed':>6} {'success':>7} {'time [s]':>8} {'actions':>7} {'idle':>5} "
          f"{'chunks':>6} {'errors':>6} {'lifted':>6}")  # fmt: skip
    for e in s["per_episode"]:
        ok = "yes" if e["success"] else "no"
        print(
            f"{e['seed']:6d} {ok:>7} {e['time_s']:8.2f} {e['actions']:7d} "
            f"{e['idle_ticks']:5d} {e['chunks']:6d} {e['errors']:6d} {e['lifted'] or '-':>6}"
        )
    mean = s["mean_time_to_success_s"]
    shown = "-" if mean is None else f"{mean:.2f} s"
    print(
        f"success {s['successes']}/{s['episodes']} ({s['success_rate']:.0%}); "
        f"mean time to success {shown}; idle ticks {s['idle_ticks']}"
    )
    if s["cubes"] > 1:  # e.g. sort: how far the failures got
        print(f"cubes placed at the end: {s['mean_placed']:.2f} of {s['cubes']} on average")
    g = s["grounding"]
    if g is not None and g["lifted"]:
        print(f"grounding: lifted the instructed {g['instructed']} cube in {g['right']} of "
              f"{g['lifted']} episodes with a lift ({g['wrong']} another cube)")  # fmt: skip


__all__ = ["register", "run"]
