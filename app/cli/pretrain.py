"""`smolvla-playground pretrain`: a `small` SmolVLA base that already sees where the cubes
are and which one an instruction names (`policy.train.pretrain`), for `finetune --policy DIR`.

1. Renders: the scripted expert runs domain-randomised episodes of `pick_place` (each colour)
   and `stack`; every `--stride`-th tick both cameras are rendered (256 px) and every cube's
   centre and the angle of its edges are projected into them (`scenes.camera`). Kept in
   `OUT/views.npz` (reused on a rerun).
2. Vision: SmolVLM's vision encoder and connector learn which of the 64 visual tokens holds
   each cube, and at what angle the cube sits in the image; the last 10% of the episodes are
   held out and scored.
3. Language (`--ground-steps`, `policy.train.pretrain.grounding`): in a `small` SmolVLA
   carrying that encoder (frozen), the VLM layers learn to say, from a random task
   instruction's tokens, where the cube it names is in both cameras; scored on the same
   held-out episodes.
4. `OUT/pretrained_model`: that SmolVLA (a random action expert), for `finetune --policy`.

`--size small-256` builds the same backbone on the renders at full resolution (256 px in
16 px patches instead of 128 px in 8 px: the same 64 tokens a camera).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from app.errors import CliError

#: The tasks the renders cycle through (episode i runs TASKS[i % 4]).
TASKS = ("pick_place(red)", "pick_place(green)", "pick_place(blue)", "stack(red,blue)")
#: The backbones `pretrain` builds (`policy.smolvla.offline.SIZES`).
PRETRAIN_SIZES = ("small", "small-256")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain",
        help="pretrain a small SmolVLA's vision encoder to find the cubes (sim renders)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", type=Path, required=True, help="directory to write")
    p.add_argument("--episodes", type=int, default=200, help="expert episodes rendered")
    p.add_argument("--stride", type=int, default=3, help="render every N-th tick (default 3)")
    p.add_argument("--seed", type=int, default=20_000, help="seed of the first episode")
    p.add_argument("--steps", type=int, default=3000, help="vision pretraining steps (batch 32)")
    p.add_argument(
        "--ground-steps",
        type=int,
        default=3000,
        help="language grounding steps of the VLM layers (batch 32; 0: none)",
    )
    p.add_argument(
        "--size",
        default="small",
        choices=PRETRAIN_SIZES,
        help="backbone: small (128 px images, 8 px patches) or small-256 (the 256 px renders "
        "in 16 px patches; the same 64 tokens a camera)",
    )
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="render processes")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.set_defaults(func=run)


def episode_views(seed: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(images uint8 (2K, 256, 256, 3), uv (2K, 3, 2) [px], visible (2K, 3), angle (2K, 3)
    [rad] of each cube's x edge in the image) of one randomised expert episode: K sampled
    ticks, top then wrist for each."""
    import app  # noqa: F401  (selects MUJOCO_GL=egl before mujoco loads)
    from app.runtime.rollout import TickLog, run_episode
    from policy.expert.scripted import ScriptedExpert
    from scenes.camera import image_angle, project
    from scenes.env import TabletopEnv
    from scenes.randomize import random_options
    from scenes.render import CameraRenderer
    from scenes.tabletop import CAMERAS, CUBE_COLORS
    from scenes.tasks import TaskSpec

    env = TabletopEnv(random_options(np.random.default_rng(10_000 + seed)))
    task = TaskSpec.parse(TASKS[seed % len(TASKS)]).build()
    log = TickLog()
    run_episode(env, task, ScriptedExpert(env.model), seed=seed, on_tick=log)
    renderer = CameraRenderer(env.model)
    bodies = [env.model.body(f"cube_{c}").id for c in CUBE_COLORS]
    images, uvs, seen, angles = [], [], [], []
    try:
        for qpos in log.qpos[::stride]:
            frames = renderer.render(qpos, CAMERAS)
            cubes = renderer.data.xpos[bodies]  # (3, 3) [m]
            edges = renderer.data.xmat[bodies].reshape(-1, 3, 3)[:, :, 0]  # cube x axes
            for cam in CAMERAS:
                uv, inside = project(renderer.model, renderer.data, cam, cubes, 256, 256)
                images.append(frames[cam])
                uvs.append(uv)
                seen.append(inside)
                angles.append(
                    image_angle(renderer.model, renderer.data, cam, cubes, edges, 256, 256)
                )
    finally:
        renderer.close()
    f32 = np.float32
    return np.stack(images), np.stack(uvs).astype(f32), np.stack(seen), np.stack(angles).astype(f32)


@contextmanager
def _bar(steps: int, desc: str) -> Iterator[Callable[[int, float], None]]:
    """A tqdm bar of `steps` training steps; yields the `on_step(step, loss)` that moves it."""
    bar = tqdm(total=steps, desc=desc, unit="step", file=sys.stderr)

    def on_step(step: int, loss: float) -> None:
        bar.update(1)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss:.3f}")

    try:
        yield on_step
    finally:
        bar.close()


def _render_all(args: argparse.Namespace, path: Path) -> None:
    from policy.train.pretrain.vision import CubeViews

    seeds = range(args.seed, args.seed + args.episodes)
    parts: list[tuple[np.ndarray, ...]] = []
    with ProcessPoolExecutor(max(1, args.workers), mp_context=get_context("spawn")) as pool:
        jobs = pool.map(episode_views, seeds, [args.stride] * len(seeds))
        for part in tqdm(jobs, total=len(seeds), desc="renders", unit="ep", file=sys.stderr):
            parts.append(part)
    views = CubeViews(*(np.concatenate(p) for p in zip(*parts, strict=True)))
    tmp = path.with_name(path.stem + ".tmp.npz")
    views.save(tmp)
    tmp.rename(path)


def _rounded(x: float) -> float | None:
    """JSON has no NaN: a score the views cannot give (no angles labelled) is null."""
    return None if np.isnan(x) else round(x, 2)


def run(args: argparse.Namespace) -> int:
    if args.episodes < 10 or args.steps < 1 or args.stride < 1 or args.ground_steps < 0:
        raise CliError(
            "--episodes must be at least 10, --steps and --stride positive, --ground-steps >= 0"
        )
    import torch

    from policy.smolvla.offline import save_pretrained_model
    from policy.train.pretrain.grounding import Grounder
    from policy.train.pretrain.vision import CubeViews, localise, make_base, pretrain
    from scenes.tabletop import CAMERAS

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    views_path = out / "views.npz"
    if not views_path.is_file():
        _render_all(args, views_path)
    views = CubeViews.load(views_path)
    train, held = views.split(0.1)
    render_s = time.perf_counter() - t0
    torch.set_num_threads(max(1, args.workers))
    with _bar(args.steps, "pretrain vision") as on_step:
        finder = pretrain(train, steps=args.steps, on_step=on_step, size=args.size)
    score = localise(finder, held)
    per_camera = {
        cam: localise(finder, held.camera(i, len(CAMERAS))) for i, cam in enumerate(CAMERAS)
    }
    print(
        f"held-out views: the cube's token right in {score.visible_accuracy:.0%} of visible "
        f"cubes (median error {score.median_error_px:.1f} px of 256; angle of its faces "
        f"{score.median_angle_error_deg:.1f} deg off, 22.5 is a guess)"
    )
    print(
        "angle error by camera: "
        + ", ".join(f"{c} {s.median_angle_error_deg:.1f} deg" for c, s in per_camera.items())
    )
    sys.stdout.flush()  # before the grounding's minutes
    # grounded, the VLM stays frozen in finetune (the action expert learns to read it): 11/30
    # held-out against 5/30 with the VLM trained too (benchmarks/README.md, sixth session)
    policy, pre, post = make_base(finder, train_expert_only=args.ground_steps > 0)
    grounding: dict[str, float] = {}
    if args.ground_steps:
        grounder = Grounder(policy, pre)
        with _bar(args.ground_steps, "ground language") as on_step:
            grounder.train(train, steps=args.ground_steps, on_step=on_step)
        g = grounder.score(held)
        grounding = {
            "ground_median_error_px": round(g.median_error_px, 2),
            "ground_within_cube": round(g.within_cube, 4),
            "ground_closest_is_named": round(g.closest_is_named, 4),
        }
    base = save_pretrained_model(out / "pretrained_model", policy, pre, post)
    summary = {
        "size": args.size,
        "views": len(views),
        "held_out_views": len(held),
        "cell_accuracy": round(score.cell_accuracy, 4),
        "visible_accuracy": round(score.visible_accuracy, 4),
        "median_error_px": round(score.median_error_px, 2),
        "median_angle_error_deg": _rounded(score.median_angle_error_deg),
        **{
            f"{cam}_{key}": _rounded(getattr(s, key))
            for cam, s in per_camera.items()
            for key in ("visible_accuracy", "median_error_px", "median_angle_error_deg")
        },
        **grounding,
        "render_s": round(render_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "base": str(base),
    }
    (out / "pretrain.json").write_text(json.dumps(summary, indent=2))
    if grounding:
        print(
            f"held-out views, a random instruction: the named cube is the one its tokens point "
            f"at in {grounding['ground_closest_is_named']:.0%} (median error "
            f"{grounding['ground_median_error_px']:.1f} px of 256)"
        )
    print(f"base written to {base}")
    if args.json:
        print(json.dumps(summary))
    return 0
