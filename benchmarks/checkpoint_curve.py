"""Success in the sim against CPU training minutes, for every checkpoint of one or more runs.

A run is a `finetune --out DIR` (any base, any demos) with `--save-freq` checkpoints, and the
wall time [s] it took, given on the command line (minutes at a checkpoint are pro rata per
step: the run's wall time on this shared 2-core VM x step / last step, plus the runs it
continues, `--continues`; the time its demos took is not counted). Each checkpoint, and
optionally a base policy as the run's minute 0 (`--start-policy`, e.g. `starter` for a run
finetuned from it), is scored by the CLI a user runs, `eval --inference stock` on `--episodes`
held-out layouts of `--task` from `--seed`, every one at the same settings (`--threshold`,
`--aggregate`, `--noise-scale`, passed to each eval: a checkpoint whose card names settings
would otherwise be scored at its card's, one without at the defaults). Each eval is cached as
`WORK/evals/<run>_<step>_s<seed>_n<n>_g<G>_<AGG>_x<S>.json` and skipped when present (so a
curve can be drawn while its runs still train), `--jobs` of them at once (or one on each of
`--cores`), each pinned to its own core with one torch thread.
`--set NAME` scores every checkpoint on a held-out set of several tasks instead (`SETS`:
`h50` is `pick_place` 6000-6049 split over the three colours, `stack` is `stack(red,blue)`
5000-5049: the starter's table, `policy_table.py`; `zone` and `zone_fresh` are `zone(red)`
5000-5049 and 8000-8049, the few-shot table's), summed.

Prints a table and writes `results/<name>.json` and `<name>.png`.

    .venv/bin/python benchmarks/checkpoint_curve.py --task "stack(red,blue)" \\
        --run from_starter /work/stack120/run_starter 880 --start-policy from_starter=starter \\
        --run small_scratch /work/stack120/run_small 1158 \\
        --run dagger_1 /work/stack120/run_dag 599 --continues dagger_1=from_starter \\
        --name learning_stack120
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.learning_starter

from benchmarks.learning_starter import CLI, RESULTS  # noqa: E402

#: Held-out sets (`--set`, and `policy_table.py --sets`): (task, first seed, episodes) each.
SETS: dict[str, list[tuple[str, int, int]]] = {
    "h50": [("pick_place(red)", 6000, 17), ("pick_place(green)", 6017, 17),
            ("pick_place(blue)", 6034, 16)],
    "hb": [(f"pick_place({c})", 5000, 10) for c in ("red", "green", "blue")],
    "hc": [("pick_place(red)", 7000, 17), ("pick_place(green)", 7017, 17),
           ("pick_place(blue)", 7034, 16)],
    "stack": [("stack(red,blue)", 5000, 50)],
    "zone": [("zone(red)", 5000, 50)],  # the few-shot table's (learning_fewshot.py)
    "zone_fresh": [("zone(red)", 8000, 50)],
    "zone_blue": [("zone(blue)", 5000, 50)],
}  # fmt: skip


def segments(args: argparse.Namespace) -> list[tuple[str, int, int]]:
    """The (task, first seed, episodes) every checkpoint is scored on: `--set`'s, or one."""
    return SETS[args.set] if args.set else [(args.task, args.seed, args.episodes)]


def eval_cmd(policy: str, segment: tuple[str, int, int], args: argparse.Namespace) -> list[str]:
    task, seed, episodes = segment
    return [*CLI, "eval", "--policy", policy, "--task", task, "--episodes", str(episodes),
            "--seed", str(seed), "--inference", "stock", "--threshold", f"{args.threshold:g}",
            "--aggregate", args.aggregate, "--noise-scale", f"{args.noise_scale:g}",
            "--threads", "1", "--json"]  # fmt: skip


def run_cached(cmd: list[str], cache: Path, core: int) -> dict:
    """The JSON line of the `eval` command `cmd` (its argv), run pinned to `core` with one torch
    thread, cached in `cache` (stderr in `cache`.log); skipped when `cache` exists."""
    if not cache.is_file():
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
        pinned = ["taskset", "-c", str(core), *cmd]
        log = cache.with_suffix(".log")
        cache.parent.mkdir(parents=True, exist_ok=True)
        with log.open("w") as err:
            proc = subprocess.run(pinned, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err,
                                  text=True)  # fmt: skip
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(pinned)} failed ({proc.returncode}); see {log}")
        cache.write_text(proc.stdout.strip().splitlines()[-1])
    return json.loads(cache.read_text())


def on_free_cores[J, R](
    jobs: Sequence[J], cores: Iterable[int], work: Callable[[J, int], R]
) -> list[R]:
    """`work(job, core)` for every job, results in order, one job at a time on each core."""
    free: queue.Queue[int] = queue.Queue()
    for core in cores:
        free.put(core)

    def on_a_free_core(job: J) -> R:
        core = free.get()
        try:
            return work(job, core)
        finally:
            free.put(core)

    with ThreadPoolExecutor(free.qsize()) as pool:
        return list(pool.map(on_a_free_core, jobs))


def evaluate(policy: str, segment: tuple[str, int, int], cache: Path, core: int,
             args: argparse.Namespace) -> dict:  # fmt: skip
    """One cached `eval` of `policy` on `segment`, pinned to `core`."""
    return run_cached(eval_cmd(policy, segment, args), cache, core)


def cache_names(args: argparse.Namespace) -> list[str]:
    """Each segment's part of an eval cache's name (one `--task`: no task in it)."""
    settings = f"g{args.threshold:g}_{args.aggregate}_x{args.noise_scale:g}"
    return [
        f"{task + '_' if args.set else ''}s{seed}_n{n}_{settings}"
        for task, seed, n in segments(args)
    ]


def points(args: argparse.Namespace) -> list[dict]:
    """(run, step, minutes, policy, caches: one per segment) of every checkpoint to score, the
    start first."""
    tags = cache_names(args)
    starts = dict(s.split("=", 1) for s in args.start_policy)
    after = dict(s.split("=", 1) for s in args.continues)
    total_min = {label: float(seconds) / 60 for label, _, seconds in args.run}
    unknown = (set(starts) | set(after) | set(after.values())) - set(total_min)
    if unknown:
        raise SystemExit(f"--start-policy/--continues name no --run label: {sorted(unknown)}")
    out = []
    for label, run_dir, seconds in args.run:
        offset, prev = 0.0, after.get(label)
        while prev is not None:  # a chain of continuations: minutes since the first began
            offset, prev = offset + total_min[prev], after.get(prev)
        ckpts = sorted((Path(run_dir) / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
        if not ckpts:
            raise SystemExit(f"{run_dir} has no checkpoints/<step> dirs")
        last = int(ckpts[-1].name)
        if label in starts:
            slug = starts[label].replace("/", "_")
            out.append(dict(run=label, step=0, minutes=0.0, policy=starts[label],
                            caches=[args.work / "evals" / f"start_{slug}_{t}.json"
                                    for t in tags]))  # fmt: skip
        for ck in ckpts:
            step = int(ck.name)
            caches = [args.work / "evals" / f"{label}_{step:06d}_{t}.json" for t in tags]
            minutes = offset + float(seconds) / 60 * step / last
            out.append(dict(run=label, step=step, minutes=minutes,
                            policy=str(ck / "pretrained_model"), caches=caches))  # fmt: skip
    return out


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    for label in dict.fromkeys(r["run"] for r in rows):
        mine = [r for r in rows if r["run"] == label]
        x = [r["minutes"] for r in mine]
        (line,) = ax.plot(x, [100 * r["success_rate"] for r in mine], "o-", lw=2,
                          label=f"{label}: success")  # fmt: skip
        ax.plot(x, [100 * r["lifted_instructed"] / r["episodes"] for r in mine], ":",
                color=line.get_color(), label=f"{label}: lifted the instructed cube")  # fmt: skip
    ax.set_xlabel("CPU training time [min] (wall, one core of a shared 2-core VM)")
    ax.set_ylabel("held-out episodes [%]")
    ax.set_ylim(-5, 105)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", help="task spec every checkpoint is scored on")
    ap.add_argument("--set", choices=SETS, help="or a held-out set of several (overrides --task, "
                    "--seed, --episodes)")  # fmt: skip
    ap.add_argument("--run", nargs=3, action="append", required=True,
                    metavar=("LABEL", "DIR", "TRAIN_S"),
                    help="a finetune's --out and its wall time [s]")  # fmt: skip
    ap.add_argument("--start-policy", action="append", default=[], metavar="LABEL=POLICY",
                    help="score POLICY as LABEL's minute 0 (its base)")  # fmt: skip
    ap.add_argument("--continues", action="append", default=[], metavar="LABEL=PREV",
                    help="LABEL was finetuned from PREV's last checkpoint: its minutes "
                    "start where PREV's end")  # fmt: skip
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=5000, help="first held-out layout")
    ap.add_argument("--threshold", type=float, default=0.7)
    ap.add_argument("--aggregate", default="latest_only")
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--jobs", type=int, default=2, help="evals at once, one core each")
    ap.add_argument("--cores", type=int, nargs="+", help="the cores they run on (default 0..)")
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "curve")
    ap.add_argument("--name", default="checkpoint_curve", help="results/<name>.json and .png")
    args = ap.parse_args(argv)
    if not (args.task or args.set):
        ap.error("give --task SPEC or --set NAME")

    todo = points(args)
    segs = segments(args)
    jobs = [(p, i) for p in todo for i in range(len(segs))]
    done = on_free_cores(
        jobs, args.cores or range(args.jobs),
        lambda job, core: evaluate(job[0]["policy"], segs[job[1]], job[0]["caches"][job[1]],
                                   core, args),
    )  # fmt: skip
    results = [done[k : k + len(segs)] for k in range(0, len(done), len(segs))]
    rows = []
    where = ", ".join(f"{t} {n} from {s}" for t, s, n in segs)
    print(f"held-out: {where}; g {args.threshold:g} {args.aggregate}, "
          f"noise {args.noise_scale:g}")  # fmt: skip
    print(f"{'run':>16} {'step':>6} {'min':>6} {'success':>8} {'lifted instructed/any':>22}")
    for p, parts in zip(todo, results, strict=True):
        grounding = [r.get("grounding") or {} for r in parts]
        wins, total = sum(r["successes"] for r in parts), sum(r["episodes"] for r in parts)
        row = dict(run=p["run"], step=p["step"], minutes=round(p["minutes"], 2),
                   policy=p["policy"], successes=wins, episodes=total,
                   success_rate=wins / total,
                   lifted_instructed=sum(g.get("right", 0) for g in grounding),
                   lifted_any=sum(g.get("lifted", 0) for g in grounding))  # fmt: skip
        rows.append(row)
        print(f"{row['run']:>16} {row['step']:>6} {row['minutes']:>6.1f} "
              f"{row['successes']:>4}/{row['episodes']:<3} "
              f"{row['lifted_instructed']:>14}/{row['lifted_any']}")  # fmt: skip
    settings = {k: getattr(args, k) for k in ("task", "episodes", "seed", "threshold",
                                              "aggregate", "noise_scale")}  # fmt: skip
    if args.set:
        settings.update(task=args.set, episodes=sum(n for _, _, n in segs), seed=None,
                        segments=segs)  # fmt: skip
    scored_by = [" ".join(eval_cmd("POLICY", seg, args)[2:]) for seg in segs]
    out = {**settings, "scored_by": scored_by[0] if len(segs) == 1 else scored_by, "rows": rows}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1))
    what = ", ".join(f"{t} {s}-{s + n - 1}" for t, s, n in segs)
    title = (f"{what}\n{sum(n for _, _, n in segs)} held-out layouts, g {args.threshold:g} "
             f"{args.aggregate}, noise {args.noise_scale:g}")  # fmt: skip
    plot(rows, RESULTS / f"{args.name}.png", title)
    print(f"wrote {RESULTS / args.name}.json and .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
