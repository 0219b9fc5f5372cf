"""Where a policy closes its jaws, relative to the cube it was told to pick: why episodes fail.

Runs `eval`'s step-locked rollout (`app.runtime.rollout.run_episode`, no added latency) of
`--policy` on `pick_place(<colour>)` for `--episodes` seeds from `--seed`, at the settings
`eval` would use (`--threshold`, `--aggregate`, `--noise-scale` left out: the policy's card's,
else g 0.7, `weighted_average`, noise 1; the ninth to eleventh sessions' rows were taken at
those defaults, so pass them to reproduce a row), and
records, every control tick, the tool centre point (TCP, between the finger pads) and the
instructed cube's centre. A *close* is a tick where the commanded gripper falls through
`CLOSE_BELOW` (SO-100 units, 0 closed .. 100 open). For each episode it reports success, the
first close that happened low (TCP within `LOW_M` of the cube's height), how far the cube was
there from where the expert lowers its open jaws around a cube (`GRASP_APPROACH_IN_TCP`, in
the TCP frame: x along the jaws' closing axis, y across it) [mm], the jaws' yaw against the
cube's faces [deg] (0: square on, 45: on the corners), and how many closes there were in
all. The expert's own closes are a few mm off; a close more than about 5 mm off towards the
fixed jaw, or 12 mm towards the moving one, misses the 2.5 cm cube.

Prints a table and writes `results/<name>.json`:

    .venv/bin/python benchmarks/grasp_offsets.py --policy starter --colour red --seed 6000 \
        --episodes 17 --name grasp_offsets_starter_red
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

RESULTS = ROOT / "benchmarks" / "results"
CLOSE_BELOW = 10.0  # [SO-100 gripper units] a commanded close passes through this (open: ~32)
LOW_M = 0.03  # [m] a close with the TCP this near the cube's centre height is a grasp attempt


def trace_episode(env, task, policy, colour: str, seed: int, settings=None) -> dict:
    """One episode's success and its closes (time [s], the cube's offset from the expert's
    grasp point in the TCP frame, x and y and their norm [mm], the TCP's height above the cube
    centre [mm])."""
    from app.runtime.rollout import run_episode
    from policy.expert.grasp import GRASP_APPROACH_IN_TCP, quat_yaw
    from scenes.tabletop import TCP_SITE
    from scenes.tasks import cube_poses

    tcp_site = env.model.site(TCP_SITE).id
    rows: list[list[float]] = []
    step = env.step

    def traced(action):  # the env's own step, then what it did
        step(action)
        tcp, cube = env.tcp_pos(), env.cube_pos(colour)
        R = env.data.site_xmat[tcp_site].reshape(3, 3)
        rel = R.T @ (cube - tcp) - GRASP_APPROACH_IN_TCP  # (3,) [m] in the TCP frame
        jaw_yaw = np.arctan2(R[1, 0], R[0, 0])  # [rad] of the closing axis, about world z
        face = (jaw_yaw - quat_yaw(cube_poses(env)[colour][3:]) + np.pi / 4) % (np.pi / 2)
        rows.append([*rel[:2], tcp[2] - cube[2], float(env.target()[5]), face - np.pi / 4])

    env.step = traced
    try:
        g, agg = (0.7, "weighted_average") if settings is None else settings
        result = run_episode(env, task, policy, seed=seed, threshold=g, aggregate=agg)
    finally:
        del env.step  # the instance attribute: the class's method again
    # (ticks, 5): cube offset x, y [m], TCP height [m], commanded gripper, yaw off the faces [rad]
    a = np.array(rows)
    grip = a[:, 3]
    closes = [i for i in range(1, len(a)) if grip[i] < CLOSE_BELOW <= grip[i - 1]]
    events = [
        {
            "t_s": round(i / 30, 2),
            "x_mm": round(1e3 * float(a[i, 0]), 1),
            "y_mm": round(1e3 * float(a[i, 1]), 1),
            "xy_mm": round(1e3 * float(np.linalg.norm(a[i, :2])), 1),
            "dz_mm": round(1e3 * float(a[i, 2]), 1),
            "yaw_deg": round(float(np.degrees(a[i, 4])), 1),
        }
        for i in closes
    ]
    low = [e for e in events if abs(e["dz_mm"]) < 1e3 * LOW_M]
    return {
        "seed": seed,
        "success": result.success,
        "lifted": result.lifted,
        "first_low_close": low[0] if low else None,
        "closes": len(events),
        "events": events,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default="starter")
    p.add_argument("--colour", default="red", choices=("red", "green", "blue"))
    p.add_argument("--seed", type=int, default=6000)
    p.add_argument("--episodes", type=int, default=17)
    p.add_argument("--name", default="grasp_offsets")
    p.add_argument("--threshold", type=float, help="default: the card's, else 0.7")
    p.add_argument("--aggregate", help="default: the card's, else weighted_average")
    p.add_argument("--noise-scale", type=float, help="default: the card's, else 1")
    args = p.parse_args(argv)

    from app.runtime.policies import load_policy
    from scenes.env import TabletopEnv
    from scenes.tasks import TaskSpec

    env = TabletopEnv()
    policy = load_policy(args.policy, env.model, inference="stock", wait=True)
    from policy.runtime.controller import AsyncConfig, recommended_async

    card = recommended_async(policy) or AsyncConfig()
    args.threshold = card.threshold if args.threshold is None else args.threshold
    args.aggregate = card.aggregate if args.aggregate is None else args.aggregate
    if args.noise_scale is not None:
        policy.noise_scale = args.noise_scale
    args.noise_scale = getattr(policy, "noise_scale", None)
    print(f"g {args.threshold:g}, {args.aggregate}, noise scale {args.noise_scale}")
    task = TaskSpec.parse(f"pick_place({args.colour})").build()
    out = []
    print("seed  success  first low close: x, y, |xy| [mm]  dz [mm]  yaw [deg]  t [s]  closes")
    for seed in range(args.seed, args.seed + args.episodes):
        r = trace_episode(env, task, policy, args.colour, seed, (args.threshold, args.aggregate))
        out.append(r)
        nan = float("nan")
        f = r["first_low_close"] or dict(x_mm=nan, y_mm=nan, xy_mm=nan, dz_mm=nan, yaw_deg=nan)
        print(
            f"{seed}  {'yes' if r['success'] else 'no ':>7}  "
            f"{f['x_mm']:>14.1f} {f['y_mm']:>5.1f} {f['xy_mm']:>5.1f}  "
            f"{f['dz_mm']:>7.1f}  {f['yaw_deg']:>9.1f}  {f.get('t_s', nan):>5.2f}  {r['closes']:>6}"
        )
    for ok in (True, False):
        xs = [
            r["first_low_close"]["xy_mm"]
            for r in out
            if r["success"] is ok and r["first_low_close"]
        ]
        if xs:
            print(
                f"{'successes' if ok else 'failures '}: first low close {np.median(xs):.1f} mm "
                f"from the grasp point (median of {len(xs)})"
            )
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{args.name}.json"
    path.write_text(json.dumps({"args": vars(args), "episodes": out}, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
