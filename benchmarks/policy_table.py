"""Several policies at one fixed setting on the same held-out layouts of `pick_place` (every
colour) and `stack(red,blue)`: success, lifts, and paired by layout against a baseline.

Every episode is `smolvla-playground eval --inference stock` (sim time, step-locked: the result
depends on the policy, the seed and the settings only), at `--threshold` / `--aggregate` /
`--noise-scale` (the starter's card's by default, passed to every eval so that each policy is
scored at the same settings whatever its card names), cached as
`WORK/evals/<label>_<task>_<seed>_<n>.json` (the eval's JSON line) and skipped when present,
one at a time on each of `--cores`, pinned to it with one torch thread.

Sets (`--sets`): `h50` pick_place 6000-6049 (red 6000-6016, green 6017-6033, blue 6034-6049),
`hb` 5000-5009 of each colour, `hc` fresh 7000-7049 (split as h50), `stack` stack(red,blue)
5000-5049, `zone` and `zone_fresh` zone(red) 5000-5049 and 8000-8049, `zone_blue` zone(blue)
5000-5049. Prints a table; writes
`results/<name>.json`.

    .venv/bin/python benchmarks/policy_table.py --policy first=/tmp/first_starter \\
        --policy starter=starter --baseline first --cores 0 1 --name starter_both
"""

from __future__ import annotations

import argparse
import json
import sys
from math import comb
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.checkpoint_curve

from benchmarks.checkpoint_curve import CLI, RESULTS, SETS, on_free_cores, run_cached  # noqa: E402


def instructed(task: str) -> str:
    """The cube `task` asks to lift: pick_place's colour, stack's top."""
    return task[task.index("(") + 1 :].split(",")[0].rstrip(")")


def evaluate(label: str, policy: str, spec: tuple[str, int, int], core: int, args) -> dict:
    task, seed, n = spec
    cmd = [*CLI, "eval", "--policy", policy, "--task", task, "--episodes", str(n), "--seed",
           str(seed), "--inference", "stock", "--threshold", f"{args.threshold:g}",
           "--aggregate", args.aggregate, "--noise-scale", f"{args.noise_scale:g}", "--threads",
           "1", "--json"]  # fmt: skip
    return run_cached(cmd, args.work / "evals" / f"{label}_{task}_{seed}_{n}.json", core)


def sign_test(b: int, c: int) -> float:
    """Two-sided sign test p for b layouts solved only by one policy, c only by the other."""
    n = b + c
    return 1.0 if n == 0 else min(1.0, 2 * sum(comb(n, i) for i in range(min(b, c) + 1)) / 2**n)


def paired(this: dict[str, bool], base: dict[str, bool], part: str) -> dict:
    """Layouts of `part` (a task name, or "all") solved only by `this`, only by `base`, and
    the sign test's p."""
    keys = [k for k in this if part == "all" or k.startswith(part + "(")]
    b = sum(this[k] and not base[k] for k in keys)
    c = sum(base[k] and not this[k] for k in keys)
    return {"only_this": b, "only_baseline": c, "p": sign_test(b, c)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", action="append", required=True, metavar="LABEL=POLICY")
    ap.add_argument("--baseline", default=None, help="the LABEL others are paired against")
    ap.add_argument("--sets", nargs="+", choices=list(SETS), default=list(SETS))
    ap.add_argument("--threshold", type=float, default=0.7)
    ap.add_argument("--aggregate", default="latest_only")
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--cores", type=int, nargs="+", default=[0], help="one eval on each at once")
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "policy_table")
    ap.add_argument("--name", default="policy_table", help="results/<name>.json")
    args = ap.parse_args()
    policies = dict(p.split("=", 1) for p in args.policy)
    if args.baseline is not None and args.baseline not in policies:
        ap.error(f"--baseline {args.baseline!r} names no --policy label ({list(policies)})")
    jobs = [(label, spec) for label in policies for s in args.sets for spec in SETS[s]]
    done = on_free_cores(
        jobs, args.cores, lambda job, core: evaluate(job[0], policies[job[0]], job[1], core, args)
    )
    results = dict(zip(jobs, done, strict=True))
    rows = []
    for label, policy in policies.items():
        row: dict = {"label": label, "policy": policy, "sets": {}, "outcome": {}}
        for s in args.sets:
            wins = n = lifted = other = 0
            for spec in SETS[s]:
                r = results[(label, spec)]
                want = instructed(spec[0])
                wins, n = wins + r["successes"], n + r["episodes"]
                for e in r["per_episode"]:
                    lifted += e["lifted"] == want
                    other += e["lifted"] not in (None, want)
                    row["outcome"][f"{spec[0]} {e['seed']}"] = bool(e["success"])
            row["sets"][s] = {"successes": wins, "episodes": n, "lifted_instructed": lifted,
                              "lifted_other": other}  # fmt: skip
        rows.append(row)
    base = next((r for r in rows if r["label"] == args.baseline), None)
    for row in rows:
        if base is not None and row is not base:
            row["paired_vs_baseline"] = {
                part: paired(row["outcome"], base["outcome"], part)
                for part in ("pick_place", "stack", "zone", "all")
            }
    print("| policy | " + " | ".join(args.sets) + " | paired vs baseline (only this / only it) |")
    print("|---" * (len(args.sets) + 2) + "|")
    for row in rows:
        cells = [f"{v['successes']}/{v['episodes']} ({v['lifted_other']} wrong lifts)"
                 for v in row["sets"].values()]  # fmt: skip
        pv = row.get("paired_vs_baseline", {})
        text = "; ".join(f"{k}: {v['only_this']} / {v['only_baseline']}, p = {v['p']:.2g}"
                         for k, v in pv.items() if v["only_this"] + v["only_baseline"])  # fmt: skip
        print(f"| {row['label']} | " + " | ".join(cells) + f" | {text} |")
    scored_by = (f"eval --inference stock --threshold {args.threshold:g} --aggregate "
                 f"{args.aggregate} --noise-scale {args.noise_scale:g} --threads 1")  # fmt: skip
    out = {"scored_by": scored_by, "sets": {s: SETS[s] for s in args.sets}, "rows": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
