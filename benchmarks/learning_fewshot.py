"""Few-shot from the starter: does finetuning on N new demos of one task beat the starter, and
`small` from scratch, on held-out layouts of that task, at the same CPU budget?

Every step is the CLI a user runs, in a subprocess, skipped when its output exists in `--work`
(so a run can be resumed):
- `demos --task TASK --episodes N --seed --demo-seed` into `WORK/demos_n<N>` (the new demos;
  seeds 700 on are in no starter dataset and in no held-out set); with `--demo-start policy`,
  DAgger demos into `WORK/dagger_n<N>`: the starter drives each for a random `--handover` time
  and the expert records the rest (what a user does by taking over from the policy);
- one `finetune` per arm into `WORK/<arm>_n<N>`, `--steps` optimizer steps (the Finetune panel's
  few-shot recipe: 1500 steps, about 8 minutes of a quiet core):
  - `finetune`: `--policy starter` on the new demos only, at `--lr`;
  - `replay`: `--policy starter` on the new demos plus the `--replay` datasets (e.g. the
    starter's own training demos, `benchmarks/learning_starter.py`'s `WORK/data/pp_*`), at
    `--lr`: the new demos teach, the old ones keep what the starter knew;
  - `scratch`: `--policy small` (random weights, its recipe) on the new demos only;
  - `starter`: no finetune, the shipped starter itself (the baseline);
  - `act`: the peer, lerobot's ACT from scratch on the new demos only (`lerobot-train
    --policy.type=act`, no pretrained ResNet offline, lr 1e-4, 50-step chunks executed whole),
    `--act-steps` optimizer steps (about 6.5 s a step here at batch 8, so the default 90 is the
    same 10 minutes of one core), scored by `lerobot-eval` through our env plugin on the same
    held-out layouts (`benchmarks/learning_act.py`); it steps synchronously (a chunk, then the
    next) and reads no instruction;
  (`--starter CKPT` puts another checkpoint in the starter's place in all three;
  `--norm-stats base|demos` is passed to `finetune` in `finetune` and `replay`: the starter's
  normalisation stats, the default since the twentieth session, or the demos', lerobot's);
- `eval --inference stock` of each on `--held-out` layouts of TASK from `--held-out-seed`
  (cached as `WORK/evals/<arm>_n<N>_s<seed>_n<n>.json`, with `_g<G>_<AGGREGATE>` added when
  the settings below are not the defaults), every arm at the same async settings
  (`--threshold`, `--aggregate`, passed to each eval: a policy whose card names settings, like
  the starter and what is finetuned from it, would otherwise be scored at its card's, and
  `small` from scratch at the defaults); `--noise-scale S` likewise passes one flow-matching
  noise scale to every eval (left out: each policy's card's, else 1).

Prints a table and writes `results/<name>.json` and `<name>.png` (success against new demos;
`--overlay LABEL=RESULTS_JSON` draws an earlier run's `finetune` arm beside it, dashed).

    .venv/bin/python benchmarks/learning_fewshot.py --task "pick_place(red)" --demos 10 \
        --arms starter replay scratch --replay benchmarks/out/starter/data/pp_{red,green,blue}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.learning_starter

from benchmarks.learning_act import eval_act, train_act  # noqa: E402
from benchmarks.learning_starter import CLI, RESULTS, run  # noqa: E402

ARMS = ("starter", "finetune", "replay", "scratch", "act")


def train(arm: str, n: int, demos: Path, args: argparse.Namespace, log: Path) -> tuple[str, float]:
    """The arm's policy (a checkpoint dir, or `starter`) and its training wall time [s]."""
    if arm == "starter":
        return args.starter, 0.0
    out = args.work / f"{arm}_n{n}"
    timing = args.work / f"{arm}_n{n}_train_s.json"
    if arm == "act" and not timing.is_file():
        t0 = time.monotonic()
        train_act(demos, out, args.act_steps, 0, 8, 1e-4, 1000, log)
        timing.write_text(json.dumps({"train_s": time.monotonic() - t0}))
    elif not timing.is_file():
        data = [demos, *(args.replay if arm == "replay" else [])]
        base = ["--policy", "small" if arm == "scratch" else args.starter]
        lr = [] if arm == "scratch" else ["--lr", f"{args.lr:g}"]
        if arm != "scratch" and args.norm_stats:
            lr += ["--norm-stats", args.norm_stats]
        t0 = time.monotonic()
        run([*CLI, "finetune", *(a for d in data for a in ("--dataset", str(d))), *base, *lr,
             "--steps", str(args.steps), "--save-freq", str(args.steps), "--out", str(out),
             "--device", "cpu"], log)  # fmt: skip
        timing.write_text(json.dumps({"train_s": time.monotonic() - t0}))
    model = out / "checkpoints" / "last" / "pretrained_model"
    return str(model), float(json.loads(timing.read_text())["train_s"])


def settings_tag(args: argparse.Namespace) -> str:
    """The eval cache's suffix for non-default settings ("" at 0.7 weighted_average, each
    policy's own noise scale)."""
    tag = "" if (args.threshold, args.aggregate) == (0.7, "weighted_average") else (
        f"_g{args.threshold:g}_{args.aggregate}")  # fmt: skip
    return tag if args.noise_scale is None else f"{tag}_noise{args.noise_scale:g}"


def evaluate(arm: str, n: int, policy: str, args: argparse.Namespace, log: Path) -> dict:
    """`eval`'s JSON report of `policy` on the held-out layouts (cached); for `act`, the same
    keys from `lerobot-eval` (which tells no lifted cube: `lifted` None in every episode)."""
    if arm == "act":
        out = args.work / "evals" / f"act_n{n}_s{args.held_out_seed}_n{args.held_out}"
        wins = eval_act(Path(policy), args.task, args.held_out, args.held_out_seed, out, log)
        per_episode = [{"success": w, "lifted": None} for w in wins]
        return {"successes": sum(wins), "episodes": len(wins), "per_episode": per_episode}
    name = f"{arm}_n{n}_s{args.held_out_seed}_n{args.held_out}{settings_tag(args)}.json"
    cache = args.work / "evals" / name
    if not cache.is_file():
        out = run([*CLI, "eval", "--policy", policy, "--task", args.task, "--episodes",
                   str(args.held_out), "--seed", str(args.held_out_seed), "--inference",
                   "stock", "--threshold", f"{args.threshold:g}", "--aggregate",
                   args.aggregate, *noise_flag(args), "--json"], log)  # fmt: skip
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(out)
    return json.loads(cache.read_text())


def noise_flag(args: argparse.Namespace) -> list[str]:
    """`eval`'s `--noise-scale` for `args.noise_scale`, or nothing (each policy's own)."""
    return [] if args.noise_scale is None else ["--noise-scale", f"{args.noise_scale:g}"]


def plot(rows: list[dict], path: Path, title: str, overlays: Sequence[str] = ()) -> None:
    """Held-out success [%] against the number of new demos, one line per arm; each overlay
    `LABEL=RESULTS_JSON` adds that earlier run's `finetune` arm, dashed, as LABEL."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    if len({r["demos"] for r in rows}) == 1:  # one demo count: a bar per arm, not a curve
        arms = [a for a in ARMS if any(r["arm"] == a for r in rows)]
        rates = [next(100 * r["success"] for r in rows if r["arm"] == a) for a in arms]
        bars = ax.bar(arms, rates, color=[f"C{ARMS.index(a)}" for a in arms])
        ax.bar_label(bars, [f"{next(r['successes'] for r in rows if r['arm'] == a)}/"
                            f"{next(r['episodes'] for r in rows if r['arm'] == a)}"
                            for a in arms])  # fmt: skip
        ax.set_xlabel(f"arm ({rows[0]['demos']} new demos)")
    else:
        for arm in ARMS:
            pts = sorted((r["demos"], 100 * r["success"]) for r in rows if r["arm"] == arm)
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", label=arm)
        for overlay in overlays:
            label, results = overlay.split("=", 1)
            old = json.loads(Path(results).read_text())["rows"]
            pts = sorted((r["demos"], 100 * r["success"]) for r in old if r["arm"] == "finetune")
            ax.plot(*zip(*pts, strict=True), "--", marker="s", color="grey", label=label)
        ax.set_xlabel("new demos")
        ax.legend()
    ax.set_ylabel("held-out success [%]")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="pick_place(red)", help="the demonstrated task spec")
    ap.add_argument("--demos", type=int, nargs="+", default=[10], help="new demos (a curve)")
    ap.add_argument("--demo-seed", type=int, default=700)
    ap.add_argument(
        "--demo-start", choices=("home", "policy"), default="home",
        help="policy: DAgger demos (`demos --start policy`): the starter drives for a random "
        "--handover time, the expert records the rest (into WORK/dagger_n<N>)",
    )  # fmt: skip
    ap.add_argument("--handover", type=float, nargs=2, default=(1.0, 8.0), metavar=("MIN", "MAX"))
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    ap.add_argument(
        "--starter", default="starter", help="the base of `finetune`/`replay` (a checkpoint)"
    )
    ap.add_argument("--replay", type=Path, nargs="*", default=[], help="datasets for `replay`")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--act-steps", type=int, default=90, help="ACT's steps (~10 min here)")
    ap.add_argument("--lr", type=float, default=1e-4, help="peak lr from the starter")
    ap.add_argument(
        "--norm-stats", choices=("base", "demos"), default=None,
        help="`finetune --norm-stats` of the finetune and replay arms (default: finetune's, "
        "base: the starter's stats)",
    )  # fmt: skip
    ap.add_argument("--held-out", type=int, default=20)
    ap.add_argument("--held-out-seed", type=int, default=5000)
    ap.add_argument("--threshold", type=float, default=0.7, help="every eval's async g")
    ap.add_argument("--aggregate", default="weighted_average", help="every eval's aggregate")
    ap.add_argument(
        "--noise-scale", type=float, default=None,
        help="every eval's flow-matching noise scale (default: each policy's card's, else 1)",
    )  # fmt: skip
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "fewshot")
    ap.add_argument("--name", default="learning_fewshot", help="results/<name>.json and .png")
    ap.add_argument(
        "--overlay",
        action="append",
        default=[],
        metavar="LABEL=RESULTS_JSON",
        help="also plot an earlier run's finetune arm (dashed), as LABEL",
    )
    args = ap.parse_args()
    if "replay" in args.arms and not args.replay:
        ap.error("the replay arm needs --replay DIR [DIR ...]")
    args.work.mkdir(parents=True, exist_ok=True)
    log = args.work / "log.txt"
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = []
    for n in args.demos:
        demos = args.work / (f"demos_n{n}" if args.demo_start == "home" else f"dagger_n{n}")
        if not demos.exists():
            dagger = ["--start", "policy", "--policy", args.starter, "--handover",
                      *(f"{h:g}" for h in args.handover)]  # fmt: skip
            run([*CLI, "demos", "--task", args.task, "--episodes", str(n), "--seed",
                 str(args.demo_seed), "--out", str(demos), "--json",
                 *(dagger if args.demo_start == "policy" else [])], log)  # fmt: skip
        for arm in args.arms:
            policy, train_s = train(arm, n if arm != "starter" else 0, demos, args, log)
            r = evaluate(arm, n if arm != "starter" else 0, policy, args, log)
            lifted = [e["lifted"] for e in r["per_episode"] if e["lifted"] is not None]
            row = {"arm": arm, "demos": n, "train_minutes": train_s / 60,
                   "success": r["successes"] / r["episodes"], "episodes": r["episodes"],
                   "successes": r["successes"],
                   "lifted": None if arm == "act" else len(lifted)}  # fmt: skip
            rows.append(row)
            print(f"{arm:8s} n={n:3d}: {r['successes']}/{r['episodes']} "
                  f"({train_s / 60:.1f} min)", flush=True)  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {"started": started, "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=2))
    title = (f"{args.task}: {args.steps} steps a run, {args.held_out} held-out layouts "
             f"from seed {args.held_out_seed}")  # fmt: skip
    plot(rows, RESULTS / f"{args.name}.png", title, args.overlay)
    print(f"| arm | new demos | train min | {args.task} held-out success | cubes lifted |\n"
          "|---|---|---|---|---|")  # fmt: skip
    for r in rows:
        lifted = "-" if r["lifted"] is None else r["lifted"]
        print(f"| {r['arm']} | {r['demos']} | {r['train_minutes']:.1f} | "
              f"{r['successes']}/{r['episodes']} | {lifted} |")  # fmt: skip


if __name__ == "__main__":
    main()
