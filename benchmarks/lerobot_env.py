"""One policy scored by lerobot's rollout on our env plugin and by our eval, in one run (issue 17).

For every task and seed, one episode each way, synchronous (a chunk is executed whole before
the next is asked for), one after the other so the host's load hits both alike:

- lerobot: the plugin's vector env (`SO100TabletopEnvConfig.create_envs(1)`: batch 1, one env
  kept for every seed, as `eval_policy` keeps it) driven by `lerobot.scripts.lerobot_eval.
  rollout`, the function `lerobot-eval`'s `eval_policy` calls per batch, with its seeds
  (``--seed + i`` at batch 1) and its success rule (a success up to the first done step);
- ours: `app.runtime.rollout.run_episode(..., threshold=0)`, what ``smolvla-playground eval
  --threshold 0`` runs, on a `TabletopEnv` kept for every seed.

Policies (`--policy`):

- ``scripted`` (default; 50 seeds per task): the expert is not a lerobot policy, so
  `ExpertAsLerobot` gives it lerobot's `reset` / `select_action`. It is privileged: it reads
  the joints and the cube poses from the env's sim, as our eval hands them to it (the env's
  observation has no cube poses, and its state is float32), after checking that the batch's
  ``observation.state`` is that sim's. When its queue is empty it asks for a chunk and pops
  one action per call; once the expert says done it holds the commanded targets, as our
  controller holds. The policy processors are identities (it has no normalisation), the env's
  are the plugin's. The env renders no camera (``cameras=()``): the expert reads none, and
  our eval renders none for it.
- ``tiny`` or a checkpoint dir (default 3 seeds): lerobot's side is `make_policy` and
  `make_pre_post_processors` as `lerobot-eval` builds them, with ``torch_seed=0`` so its flow
  noise restarts each episode; ours is `SmolVLABackend.load(..., fast=None)`
  (``--inference stock``), whose own noise generator restarts at `NOISE_SEED` = 0. The env
  renders both cameras every `--image-stride` ticks (default: the checkpoint's
  `n_action_steps`, the ticks at which SmolVLA reads images, so the episode is the same as at
  stride 1; lerobot-eval's default is 1 and costs two renders a tick).

Per seed: success, episode ticks and final ``qpos`` each way. Per task: the success rate each
way, the seeds whose success differs (must be none: a difference is a bug in one of the two),
those whose trajectory differs (ticks or final state), and env steps per second each way
(episode ticks over the wall time of the episodes, policy inference included; no eval videos).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lerobot_env.py   # the expert, 50 seeds
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lerobot_env.py --policy tiny --seeds 5

Writes benchmarks/results/lerobot_env.json (a checkpoint: ``lerobot_env_<name>.json``; ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks.host
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot.scripts.lerobot_eval as lerobot_eval  # noqa: E402
import torch  # noqa: E402
from lerobot.utils.constants import OBS_STATE  # noqa: E402
from lerobot.utils.import_utils import register_third_party_plugins  # noqa: E402

from app.runtime.observe import observation  # noqa: E402
from app.runtime.rollout import run_episode  # noqa: E402
from benchmarks.host import cpu_times, steal_share  # noqa: E402
from policy.expert.scripted import ScriptedExpert  # noqa: E402
from policy.types import Policy  # noqa: E402
from scenes.env import TabletopEnv  # noqa: E402
from scenes.tasks import TaskSpec  # noqa: E402

# no per-step progress bar in each rollout (lerobot turns it off the same way under slurm)
lerobot_eval.inside_slurm = lambda: True

DEFAULT_TASKS = ("pick_place", "stack", "sort")
DEFAULT_SEEDS = {"scripted": 50, "checkpoint": 3}
RESULTS = Path(__file__).resolve().parent / "results"  # lerobot_env.json, lerobot_env_tiny.json


class ExpertAsLerobot(torch.nn.Module):
    """The scripted expert behind lerobot's policy calls, synchronous: a chunk when empty."""

    def __init__(self, sim: TabletopEnv) -> None:
        super().__init__()
        self.sim = sim  # the sim of the env lerobot steps (read, never stepped here)
        self.expert = ScriptedExpert(sim.model)
        self.queue: list[np.ndarray] = []  # (6,) SO-100 units each
        self.done = False

    def reset(self) -> None:
        self.expert.reset()
        self.queue, self.done = [], False

    def select_action(self, batch: dict[str, Any]) -> torch.Tensor:
        """(1, 6) SO-100 units, float64 like our controller's targets."""
        state = batch[OBS_STATE][0].numpy()  # (6,) float32, the env's agent_pos
        if not np.array_equal(state, self.sim.joints().astype(np.float32)):
            raise RuntimeError("the adapter reads another sim than the env lerobot steps")
        if not self.queue and not self.done:
            chunk = self.expert.infer(observation(self.sim.snapshot(), batch["task"][0]))
            self.queue, self.done = list(chunk.actions), chunk.done
        if not self.queue:  # done: hold the commanded targets
            return torch.as_tensor(self.sim.target())[None]
        return torch.as_tensor(self.queue.pop(0))[None]


def _identity(x: Any) -> Any:
    return x


@dataclass(frozen=True)
class Episode:
    """One episode one way; ticks are 30 Hz control ticks."""

    success: bool
    ticks: int
    wall_s: float  # [s]


class LerobotSide:
    """lerobot's rollout on the plugin's vector env (batch 1) for one task."""

    def __init__(self, cfg: Any, make_policy: Callable[[TabletopEnv], Any], *processors: Any):
        """`make_policy(sim)`: the lerobot policy, given the sim of the env it will drive.
        `processors`: (pre, post, env_pre, env_post) as `rollout` takes them."""
        self.vec = cfg.create_envs(1)[cfg.type][0]
        self.sim: TabletopEnv = self.vec.envs[0].unwrapped.sim
        self.policy = make_policy(self.sim)
        self.pre, self.post, self.env_pre, self.env_post = processors

    def episode(self, seed: int) -> tuple[Episode, np.ndarray]:
        """One episode of `seed`: its outcome and the final qpos."""
        t0 = time.perf_counter()
        data = lerobot_eval.rollout(
            self.vec, self.policy, self.env_pre, self.env_post, self.pre, self.post, seeds=[seed]
        )
        wall = time.perf_counter() - t0
        # eval_policy's rule: success at any step up to the first done (batch 1: the last step)
        n_steps = data["done"].shape[1]
        done_ix = int(torch.argmax(data["done"][0].to(int)))
        mask = torch.arange(n_steps) <= done_ix + 1
        success = bool((data["success"][0] & mask).any())
        return Episode(success, n_steps, wall), self.sim.data.qpos.copy()

    def close(self) -> None:
        self.vec.close()


class OurSide:
    """Our eval's synchronous episode (`run_episode`, threshold 0) for one task."""

    def __init__(self, task_spec: str, make_policy: Callable[[TabletopEnv], Policy]) -> None:
        self.task = TaskSpec.parse(task_spec).build()
        self.env = TabletopEnv()
        self.policy = make_policy(self.env)

    def episode(self, seed: int) -> tuple[Episode, np.ndarray]:
        """One episode of `seed`: its outcome and the final qpos."""
        t0 = time.perf_counter()
        r = run_episode(self.env, self.task, self.policy, seed=seed, threshold=0.0)
        wall = time.perf_counter() - t0
        return Episode(r.success, r.ticks, wall), self.env.data.qpos.copy()


def sides(
    plugin: Any, args: argparse.Namespace, spec: str, loaded: dict[str, Any]
) -> tuple[LerobotSide, OurSide, dict[str, Any]]:
    """(lerobot's side, ours, the env's settings) for task `spec` and the chosen policy."""
    if args.policy == "scripted":
        cfg = plugin.SO100TabletopEnvConfig(task=spec, cameras=())
        theirs = LerobotSide(cfg, ExpertAsLerobot, _identity, _identity, *cfg.get_env_processors())
        ours = OurSide(spec, lambda env: ScriptedExpert(env.model))
        return theirs, ours, {"cameras": [], "image_stride": None, "torch_seed": None}
    from lerobot.envs.factory import make_env_pre_post_processors

    from policy.smolvla.backend import NOISE_SEED

    stride = args.image_stride or loaded["n_action_steps"]
    cfg = plugin.SO100TabletopEnvConfig(task=spec, image_stride=stride, torch_seed=NOISE_SEED)
    env_pre, env_post = make_env_pre_post_processors(cfg, loaded["cfg"])
    theirs = LerobotSide(
        cfg, lambda _sim: loaded["policy"], loaded["pre"], loaded["post"], env_pre, env_post
    )
    ours = OurSide(spec, lambda _env: loaded["backend"])
    settings = {"cameras": list(cfg.cameras), "image_stride": stride, "torch_seed": NOISE_SEED}
    return theirs, ours, settings


def load_checkpoint(plugin: Any, spec: str) -> dict[str, Any]:
    """The checkpoint both ways: lerobot's policy and processors, and our stock backend."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from policy.smolvla.backend import SmolVLABackend, tiny_checkpoint
    from policy.smolvla.checkpoint import resolve_checkpoint

    ckpt = tiny_checkpoint() if spec == "tiny" else resolve_checkpoint(Path(spec))
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path, cfg.device = ckpt, "cpu"
    policy = make_policy(cfg, env_cfg=plugin.SO100TabletopEnvConfig(task="pick_place"))
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(ckpt),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    backend = SmolVLABackend.load(ckpt, device="cpu", name=spec, fast=None)
    return {
        "cfg": cfg,
        "policy": policy,
        "pre": pre,
        "post": post,
        "backend": backend,
        "checkpoint": str(ckpt),
        "n_action_steps": int(cfg.n_action_steps),
    }


def rate(eps: list[Episode]) -> dict[str, float]:
    ticks, wall = sum(e.ticks for e in eps), sum(e.wall_s for e in eps)
    return {
        "success_rate": float(np.mean([e.success for e in eps])),
        "env_steps": ticks,
        "wall_s": wall,
        "env_steps_per_s": ticks / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="scripted", help="scripted, tiny or a checkpoint dir")
    ap.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS), help="e.g. stack(red,blue)")
    ap.add_argument("--seeds", type=int, default=None, help="per task (50 scripted, 3 SmolVLA)")
    ap.add_argument("--seed", type=int, default=0, help="the first seed (lerobot-eval --seed)")
    ap.add_argument(
        "--image-stride",
        type=int,
        default=None,
        help="[ticks] the env renders every N (default: n_action_steps)",
    )
    ap.add_argument("--out", type=Path, default=None, help="default results/lerobot_env*.json")
    args = ap.parse_args()
    if args.out is None:
        suffix = "" if args.policy == "scripted" else "_" + Path(args.policy).name
        args.out = RESULTS / f"lerobot_env{suffix}.json"
    n = args.seeds or DEFAULT_SEEDS["scripted" if args.policy == "scripted" else "checkpoint"]

    register_third_party_plugins()
    import lerobot_env_so100_tabletop as plugin

    loaded = {} if args.policy == "scripted" else load_checkpoint(plugin, args.policy)
    load0, cpu0, t_run = os.getloadavg(), cpu_times(), time.perf_counter()
    report: dict[str, Any] = {
        "policy": args.policy,
        "checkpoint": loaded.get("checkpoint"),
        "seeds": list(range(args.seed, args.seed + n)),
        "host": {
            "machine": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "affinity": sorted(os.sched_getaffinity(0)),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "torch_threads": torch.get_num_threads(),
            "load_avg_start": load0,
        },
        "tasks": {},
    }
    print(f"{args.policy}, seeds {args.seed}..{args.seed + n - 1}, load {load0[0]:.1f}")
    head = (
        f"{'task':16} {'seeds':>5} {'lerobot':>8} {'ours':>6} {'disagree':>8} "
        f"{'same traj':>9} {'steps/s lerobot':>15} {'ours':>7} {'ratio':>6}"
    )
    rows = []
    for text in args.tasks:
        spec = str(TaskSpec.parse(text).build().spec)
        theirs, ours, env_settings = sides(plugin, args, spec, loaded)
        episodes = []
        try:
            for seed in report["seeds"]:
                a, qa = theirs.episode(seed)
                b, qb = ours.episode(seed)
                diff = float(np.max(np.abs(qa - qb)))
                episodes.append(
                    {
                        "seed": seed,
                        "lerobot": asdict(a),
                        "ours": asdict(b),
                        "max_abs_qpos_diff": diff,
                    }
                )
                print(
                    f"  {spec} seed {seed}: lerobot {a.success} {a.ticks} ticks "
                    f"{a.wall_s:.2f} s, ours {b.success} {b.ticks} ticks {b.wall_s:.2f} s, "
                    f"qpos diff {diff:.2g}",
                    flush=True,
                )
        finally:
            theirs.close()
        lr = rate([Episode(**e["lerobot"]) for e in episodes])
        us = rate([Episode(**e["ours"]) for e in episodes])
        disagree = [e["seed"] for e in episodes if e["lerobot"]["success"] != e["ours"]["success"]]
        differ = [
            e["seed"]
            for e in episodes
            if e["lerobot"]["ticks"] != e["ours"]["ticks"] or e["max_abs_qpos_diff"] > 0
        ]
        report["tasks"][spec] = {
            "env": env_settings,
            "lerobot": lr,
            "ours": us,
            "disagreeing_seeds": disagree,
            "trajectory_differs": differ,
            "episodes": episodes,
        }
        rows.append(
            f"{spec:16} {n:5d} {lr['success_rate']:8.0%} {us['success_rate']:6.0%} "
            f"{len(disagree):8d} {n - len(differ):5d}/{n:<3d} {lr['env_steps_per_s']:15.1f} "
            f"{us['env_steps_per_s']:7.1f} {lr['env_steps_per_s'] / us['env_steps_per_s']:6.2f}"
        )
        if disagree:
            print(f"  DISAGREE on {spec}: seeds {disagree}", flush=True)
    report["host"].update(
        load_avg_end=os.getloadavg(),
        cpu_steal_share=steal_share(cpu0, cpu_times()),
        run_wall_s=time.perf_counter() - t_run,
    )
    print(head, *rows, sep="\n")
    print(
        f"load {report['host']['load_avg_end'][0]:.1f} at the end, "
        f"steal {report['host']['cpu_steal_share']:.0%}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
