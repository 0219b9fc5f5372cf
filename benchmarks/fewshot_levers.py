"""Levers of the few-shot recipe that `finetune` has no flag for: lerobot-train arguments added
to the default (from the starter, its recipe's steps, batch and lr, one checkpoint), each scored
on held-out sets and paired by layout against a baseline.

- `--lever LABEL="ARGS"` trains one run from the starter on the `--demos` datasets through
  `policy.train.job.FinetuneJob` (the code path of `finetune` and the Finetune panel) with ARGS,
  lerobot-train arguments, added last (e.g. `--policy.chunk_size=30 --policy.n_action_steps=30`,
  `--dataset.image_transforms.enable=true`; `LABEL=` is the default itself), into WORK/LABEL,
  timed (WORK/LABEL_train_s.json, wall [s]); skipped when that file exists. A run is the
  default's, its blend with the starter included (WORK/LABEL/blended, the few-shot recipe's
  share; the runs of results before the twenty-third session had none): score the finetune
  alone with `--policy L=WORK/LABEL/checkpoints/last/pretrained_model`. Runs train one at a
  time on each of `--cores`, pinned to it (lerobot-train inherits the core).
- `--exec LABEL=LEVER:STEPS` scores the checkpoint of LEVER (a `--lever` or `--policy` label)
  executing only the first STEPS actions of each chunk (its config's `n_action_steps`; the
  policy still predicts its whole chunk): what a shorter chunk changes at inference alone.
- `--blend LABEL=SOURCE:SHARE` scores SOURCE (a `--lever` or `--policy` label) blended with the
  starter it was finetuned from, `(1 - SHARE) * starter + SHARE * SOURCE` in every weight
  (`smolvla-playground blend`, `policy.smolvla.blend`; WiSE-FT): no training.
- `--policy LABEL=POLICY` adds a policy trained elsewhere (e.g. an earlier run of the default).

Then `policy_table.py` scores them all (`eval --inference stock` at the starter's card settings,
cached in WORK/table) and pairs each with `--baseline`; this script adds each lever's arguments
and wall time to its `results/<name>.json`.

    .venv/bin/python benchmarks/fewshot_levers.py --demos DEMOS --sets zone --cores 0 1 \\
        --lever default= --lever chunk30="--policy.chunk_size=30 --policy.n_action_steps=30" \\
        --exec exec30=default:30 --blend wise50=default:0.5 --baseline default \\
        --work /tmp/levers --name fewshot_levers
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.checkpoint_curve, policy

from benchmarks.checkpoint_curve import RESULTS, SETS, on_free_cores  # noqa: E402
from policy.smolvla.blend import blend_checkpoints  # noqa: E402
from policy.smolvla.checkpoint import resolve_checkpoint  # noqa: E402
from policy.smolvla.starter import starter_checkpoint  # noqa: E402


def train(label: str, args_text: str, demos: list[Path], work: Path, core: int) -> float:
    """Train lever `label` pinned to `core`; its wall time [s] (cached)."""
    from policy.train.job import FinetuneJob, FinetuneRequest
    from policy.train.recipe import recipe_for

    timing = work / f"{label}_train_s.json"
    if not timing.is_file():
        os.sched_setaffinity(0, {core})  # this thread; the job's thread and lerobot-train inherit
        recipe = recipe_for("starter")
        extra = tuple(shlex.split(args_text))
        request = FinetuneRequest(
            datasets=tuple(demos),
            policy="starter",
            steps=recipe.steps,
            batch_size=recipe.batch_size,
            out_dir=work / label,
            save_freq=recipe.steps,
            device="cpu",
            extra_args=extra,
        )
        t0 = time.monotonic()
        job = FinetuneJob(request)
        job.start()
        p = job.wait()
        if p.state != "done":
            raise RuntimeError(f"lever {label} failed: {p.error}\n" + "\n".join(p.log_tail))
        timing.write_text(json.dumps({"train_s": time.monotonic() - t0, "args": list(extra)}))
    return float(json.loads(timing.read_text())["train_s"])


def executing(source: Path, steps: int, out: Path) -> Path:
    """A copy of checkpoint `source` whose config executes `steps` actions of each chunk."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(source, out)
    config = json.loads((out / "config.json").read_text())
    if not 0 < steps <= config["chunk_size"]:
        raise ValueError(f"{steps} steps of a {config['chunk_size']}-action chunk")
    config["n_action_steps"] = steps
    (out / "config.json").write_text(json.dumps(config, indent=4))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, nargs="+", required=True, help="the new demos")
    ap.add_argument("--lever", action="append", default=[], metavar='LABEL="ARGS"')
    ap.add_argument("--exec", action="append", default=[], metavar="LABEL=LEVER:STEPS")
    ap.add_argument("--blend", action="append", default=[], metavar="LABEL=SOURCE:SHARE")
    ap.add_argument("--policy", action="append", default=[], metavar="LABEL=POLICY")
    ap.add_argument("--baseline", required=True, help="the LABEL others are paired against")
    ap.add_argument("--sets", nargs="+", choices=list(SETS), default=["zone"])
    ap.add_argument("--cores", type=int, nargs="+", default=[0])
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "levers")
    ap.add_argument("--name", default="fewshot_levers", help="results/<name>.json")
    args = ap.parse_args()
    levers = dict(lv.split("=", 1) for lv in args.lever)
    args.work.mkdir(parents=True, exist_ok=True)
    wall = dict(zip(levers, on_free_cores(
        list(levers), args.cores,
        lambda label, core: train(label, levers[label], args.demos, args.work, core)),
        strict=True))  # fmt: skip
    policies = {label: str(args.work / label) for label in levers}
    policies.update(p.split("=", 1) for p in args.policy)
    for spec in args.exec:
        label, rest = spec.split("=", 1)
        lever, steps = rest.rsplit(":", 1)
        source = resolve_checkpoint(policies[lever])
        policies[label] = str(executing(source, int(steps), args.work / label))
    for spec in args.blend:
        label, rest = spec.split("=", 1)
        source, share = rest.rsplit(":", 1)
        out = args.work / label
        if out.exists():
            shutil.rmtree(out)
        policies[label] = str(
            blend_checkpoints(starter_checkpoint(), policies[source], float(share), out)
        )
    cmd = [sys.executable, str(ROOT / "benchmarks" / "policy_table.py"), "--baseline",
           args.baseline, "--sets", *args.sets, "--cores", *map(str, args.cores), "--work",
           str(args.work / "table"), "--name", args.name,
           *(a for label, p in policies.items() for a in ("--policy", f"{label}={p}"))]  # fmt: skip
    subprocess.run(cmd, check=True)
    results = RESULTS / f"{args.name}.json"
    out = json.loads(results.read_text())
    out["demos"] = [str(d) for d in args.demos]
    out["levers"] = {label: {"args": shlex.split(text), "train_s": wall[label]}
                     for label, text in levers.items()}  # fmt: skip
    out["exec"] = args.exec
    out["blend"] = args.blend
    results.write_text(json.dumps(out, indent=1))
    for label, s in wall.items():
        print(f"{label}: trained in {s / 60:.1f} min ({levers[label] or 'the default'})")


if __name__ == "__main__":
    main()
