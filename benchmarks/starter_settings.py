"""One policy under several async settings (threshold g, aggregate function, and optionally the
flow-matching noise scale): held-out success per setting and, paired by layout, against the
first setting.

Every episode is `smolvla-playground eval --inference stock` (sim time, step-locked: the result
depends on the seed and the settings only), in a subprocess, cached as
`WORK/<g>_<aggregate>_<colour>_s<seed>_n<n>.json` (the eval's JSON line), so a run resumes.
A setting `G:AGGREGATE:S` also passes `eval --noise-scale S` (cache `..._noise<S>.json`);
without `:S` each eval runs at the policy's card's noise scale (the starter's: 0).
Held-out layouts: 6000-6049 (red 6000-6016, green 6017-6033, blue 6034-6049, never in the
starter's demos) and, with `--set both`, 5000-5009 of each colour too; `--set fresh` scores
7000-7049 instead (split by colour as 6000-6049), layouts no setting was chosen on. The
paired comparison counts the layouts only one of two settings solves and gives the two-sided
sign-test p.
`--latency S` adds S seconds of step-locked compute latency to every chunk (`eval --latency`:
the sim advances while a chunk is pending, as in the app; cache `..._lat<S>.json`).

    .venv/bin/python benchmarks/starter_settings.py --policy starter \\
        --settings 0.9:weighted_average 0.9:latest_only 0.9:conservative --set both --jobs 2
    .venv/bin/python benchmarks/starter_settings.py --settings 0.9:weighted_average \
        0.9:latest_only 0.7:latest_only --latency 0.2 --name starter_settings_latency
    .venv/bin/python benchmarks/starter_settings.py --settings 0.7:latest_only:1 \
        0.7:latest_only:0 --set both --jobs 2 --name starter_noise

Prints a table; writes `results/<name>.json`.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CLI = [sys.executable, "-m", "app.cli.main"]
#: (colour, first seed, episodes) of each held-out set
SETS = {
    "h50": (("red", 6000, 17), ("green", 6017, 17), ("blue", 6034, 16)),
    "hb": (("red", 5000, 10), ("green", 5000, 10), ("blue", 5000, 10)),
    "hc": (("red", 7000, 17), ("green", 7017, 17), ("blue", 7034, 16)),
}
#: `--set` name -> the sets it scores
CHOICES = {"h50": ("h50",), "both": ("h50", "hb"), "fresh": ("hc",)}


def evaluate(
    args: argparse.Namespace,
    g: float,
    agg: str,
    noise: float | None,
    colour: str,
    seed: int,
    n: int,
) -> dict:
    """The eval JSON of one colour's layouts at (g, agg, noise), from the cache or run now."""
    lat = f"_lat{args.latency:g}" if args.latency else ""
    tag = "" if noise is None else f"_noise{noise:g}"
    cache = args.work / f"{g:g}_{agg}_{colour}_s{seed}_n{n}{lat}{tag}.json"
    if not cache.is_file():
        cmd = [*CLI, "eval", "--policy", args.policy, "--task", f"pick_place({colour})",
               "--seed", str(seed), "--episodes", str(n), "--inference", "stock",
               "--threshold", f"{g:g}", "--aggregate", agg, "--latency", f"{args.latency:g}",
               *([] if noise is None else ["--noise-scale", f"{noise:g}"]), "--json"]  # fmt: skip
        out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(out.strip().splitlines()[-1])
    return json.loads(cache.read_text())


def sign_test(a_only: int, b_only: int) -> float:
    """Two-sided sign-test p of `a_only` against `b_only` discordant pairs."""
    n, k = a_only + b_only, min(a_only, b_only)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="starter")
    ap.add_argument(
        "--settings", nargs="+", required=True, metavar="G:AGGREGATE[:NOISE]",
        help="settings to compare; the first is the baseline of the paired comparison",
    )  # fmt: skip
    ap.add_argument(
        "--set", choices=tuple(CHOICES), default="h50",
        help="held-out layouts: h50, both (h50 and hb) or fresh (hc: to confirm settings chosen "
        "on the others)",
    )  # fmt: skip
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "settings")
    ap.add_argument("--name", default="starter_settings", help="results/<name>.json")
    ap.add_argument("--jobs", type=int, default=1, help="evals run at once (one core each)")
    ap.add_argument(
        "--latency", type=float, default=0.0,
        help="step-locked compute latency of every chunk [s] (eval --latency; the app's on one "
        "core is about 0.2)",
    )  # fmt: skip
    args = ap.parse_args()
    settings = []
    for text in args.settings:
        g, _, rest = text.partition(":")
        agg, _, noise = rest.partition(":")
        settings.append((float(g), agg or "weighted_average", float(noise) if noise else None))
    sets = CHOICES[args.set]
    runs = [(*s, *part) for s in settings for name in sets for part in SETS[name]]
    result: dict[tuple, dict] = {}
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(evaluate, args, *job): job for job in runs}
        for future in tqdm(as_completed(futures), total=len(runs), desc="evals", unit="eval"):
            result[futures[future]] = future.result()
    rows = []
    for g, agg, noise in settings:
        outcome: dict[str, bool] = {}  # "colour seed" -> success
        lifted = right = 0
        per_set = {}
        for name in sets:
            wins = total = 0
            for colour, seed, n in SETS[name]:
                r = result[(g, agg, noise, colour, seed, n)]
                wins, total = wins + r["successes"], total + r["episodes"]
                for e in r["per_episode"]:
                    outcome[f"{colour} {e['seed']}"] = bool(e["success"])
                    lifted += e["lifted"] is not None
                    right += e["lifted"] == colour
            per_set[name] = f"{wins}/{total}"
        rows.append({"threshold": g, "aggregate": agg, "noise_scale": noise, "held_out": per_set,
                     "successes": sum(outcome.values()), "episodes": len(outcome),
                     "lifted": lifted, "lifted_instructed": right,
                     "outcome": outcome})  # fmt: skip
    base = rows[0]
    for r in rows:
        a_only = sum(r["outcome"][k] and not base["outcome"][k] for k in base["outcome"])
        b_only = sum(base["outcome"][k] and not r["outcome"][k] for k in base["outcome"])
        r["paired_vs_first"] = {"only_this": a_only, "only_first": b_only,
                                "sign_test_p": round(sign_test(a_only, b_only), 4)}  # fmt: skip
    print(f"{args.policy}, eval --inference stock, {args.latency:g} s latency, paired against "
          f"g {base['threshold']:g} {base['aggregate']}")  # fmt: skip
    print("| g | aggregate | noise | " + " | ".join(sets) + " | all | lifted: instructed / all "
          "| solved only here / only by the first | sign test p |")  # fmt: skip
    print("|---|---|---|" + "---|" * len(sets) + "---|---|---|---|")
    for r in rows:
        p = r["paired_vs_first"]
        cells = " | ".join(r["held_out"][s] for s in sets)
        noise = "card" if r["noise_scale"] is None else f"{r['noise_scale']:g}"
        print(f"| {r['threshold']:g} | {r['aggregate']} | {noise} | {cells} | "
              f"{r['successes']}/{r['episodes']} | {r['lifted_instructed']} / {r['lifted']} | "
              f"{p['only_this']} / {p['only_first']} | {p['sign_test_p']:g} |")  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    scored = f"eval --inference stock --latency {args.latency:g}" if args.latency else (
        "eval --inference stock, no added latency")  # fmt: skip
    out = {"policy": args.policy, "scored_by": scored, "latency_s": args.latency,
           "sets": {s: SETS[s] for s in sets}, "rows": rows}  # fmt: skip
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
