"""The few-shot finetune blended with the starter, as a picture: held-out success of the starter,
the finetune and its blends, one group of bars per demo set, from `fewshot_levers.py --blend`
results (`results/fewshot_blend_*.json`). Prints the table it draws; writes `results/<name>.png`.

    .venv/bin/python benchmarks/blend_plot.py --result "zone(red) set 1=fewshot_blend_zone" \\
        --result "pick_place=fewshot_blend_pick_place" --name fewshot_blend
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
#: label in the results -> what the legend says, in the order drawn
ARMS = {
    "starter": "the starter",
    "default": "finetuned (the finetune alone)",
    "wise50": "blend, share 0.5",
    "wise75": "blend, share 0.75",
}
COLOURS = ("#9aa0a6", "#e8641a", "#7fb3e0", "#1f6fb5")


def rate(result: dict, label: str) -> tuple[int, int] | None:
    """(successes, episodes) of `label` over every set of `result`, None if it has no row."""
    for row in result["rows"]:
        if row["label"] == label:
            sets = row["sets"].values()
            return sum(s["successes"] for s in sets), sum(s["episodes"] for s in sets)
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--result", action="append", required=True, metavar="TITLE=NAME")
    ap.add_argument("--name", default="fewshot_blend", help="results/<name>.png")
    args = ap.parse_args()
    groups = [r.split("=", 1) for r in args.result]
    table = {
        title: {a: rate(json.loads((RESULTS / f"{n}.json").read_text()), a) for a in ARMS}
        for title, n in groups
    }
    print("| demo set | " + " | ".join(ARMS.values()) + " |")
    print("|---" * (len(ARMS) + 1) + "|")
    for title, row in table.items():
        cells = [f"{r[0]}/{r[1]}" if r else "" for r in row.values()]
        print(f"| {title} | " + " | ".join(cells) + " |")
    fig, ax = plt.subplots(figsize=(9, 4.2))
    x = np.arange(len(table))
    width = 0.8 / len(ARMS)
    for i, (arm, legend) in enumerate(ARMS.items()):
        pct = [100 * r[0] / r[1] if (r := row[arm]) else np.nan for row in table.values()]
        bars = ax.bar(
            x + (i - (len(ARMS) - 1) / 2) * width, pct, width, label=legend, color=COLOURS[i]
        )
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=1)
    ax.set_xticks(x, [title.replace(", ", "\n") for title in table])
    ax.set_ylabel("held-out success [%] (50 layouts)")
    ax.set_ylim(0, 100)
    ax.set_title("10 new demos, few-shot from the starter: the finetune blended with the starter")
    ax.legend(loc="upper left", fontsize=8, ncols=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out = RESULTS / f"{args.name}.png"
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
