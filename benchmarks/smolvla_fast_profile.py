"""Where a fast-path SmolVLA chunk spends its time, op by op (torch.profiler, CPU).

Full size, random weights, the same inputs as `smolvla_fast_latency.py` (two 256 px cameras
padded to 512, 10 flow steps, one 50-action chunk). After `--warm` untimed chunks, profiles
`--chunks` chunks of one preset and prints the ops by self CPU time: total per chunk [ms], share
of the profiled time [%], and calls per chunk. Attention rows are split by input shape, so the
vision tower's (2 images, 12 heads, 1024 tokens) stand apart from the expert's. Shares are
ratios within one run, so they hold on a noisy host where absolute times do not. Writes
`benchmarks/results/smolvla_fast_profile.json`.

    .venv/bin/python benchmarks/smolvla_fast_profile.py [--preset fast-2threads] [--chunks 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from benchmarks.smolvla_fast_latency import make_inputs  # noqa: E402
from policy import smolvla_fast as sf  # noqa: E402
from policy.smolvla_offline import (  # noqa: E402
    build_smolvlm_dir,
    make_random_policy,
    make_smolvla_config,
)

OUT = ROOT / "benchmarks" / "results" / "smolvla_fast_profile.json"
#: ops whose rows are split by input shape (the rest are summed over shapes)
BY_SHAPE = ("aten::_scaled_dot_product_flash_attention_for_cpu",)


def op_rows(prof: Any, chunks: int) -> list[dict[str, Any]]:
    """Ops by self CPU time: name, shapes (attention only), ms per chunk, share, calls/chunk."""
    total_us = sum(e.self_cpu_time_total for e in prof.key_averages())
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for e in prof.key_averages(group_by_input_shape=True):
        shape = str(e.input_shapes[:3]) if e.key in BY_SHAPE else ""
        row = rows.setdefault((e.key, shape), {"op": e.key, "shapes": shape, "us": 0, "calls": 0})
        row["us"] += e.self_cpu_time_total
        row["calls"] += e.count
    out = sorted(rows.values(), key=lambda r: -r["us"])
    return [
        {
            "op": r["op"],
            "shapes": r["shapes"],
            "ms_per_chunk": r["us"] / 1e3 / chunks,
            "share": r["us"] / total_us,
            "calls_per_chunk": r["calls"] / chunks,
        }
        for r in out
    ]


def run(preset: str, chunks: int, warm: int) -> dict[str, Any]:
    config = make_smolvla_config(build_smolvlm_dir("full"), "full")
    policy, pre, _ = make_random_policy(config, seed=0)
    batch, noise = make_inputs(pre, config.chunk_size, config.max_action_dim)
    handle = sf.accelerate(policy, preset)
    if handle.fast is None:
        raise SystemExit(f"{preset}: fell back to stock ({handle.fallback_reason})")
    for _ in range(warm):
        handle.predict_action_chunk(batch, noise=noise.clone())
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(chunks):
            handle.predict_action_chunk(batch, noise=noise.clone())
    return {
        "what": "self CPU time per op, full-size SmolVLA fast path, one 50-action chunk",
        "preset": preset,
        "summary": sf.get_preset(preset).summary,
        "chunks": chunks,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_avg": os.getloadavg(),
        "ops": op_rows(prof, chunks),
    }


def table(report: dict[str, Any], top: int = 12) -> str:
    lines = ["| op | input shapes | ms / chunk | share | calls / chunk |", "|---|---|---|---|---|"]
    ops = report["ops"]
    for r in ops[:top]:
        lines.append(
            f"| {r['op']} | {r['shapes']} | {r['ms_per_chunk']:.0f} | {r['share']:.1%} "
            f"| {r['calls_per_chunk']:.0f} |"
        )
    rest = ops[top:]
    lines.append(
        f"| {len(rest)} other ops | | {sum(r['ms_per_chunk'] for r in rest):.0f} "
        f"| {sum(r['share'] for r in rest):.1%} | {sum(r['calls_per_chunk'] for r in rest):.0f} |"
    )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="fast-2threads", choices=sorted(sf.PRESETS))
    ap.add_argument("--chunks", type=int, default=3, help="profiled chunks (default 3)")
    ap.add_argument("--warm", type=int, default=3, help="untimed chunks first (default 3)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.chunks < 1 or args.warm < 0:
        ap.error("--chunks must be >= 1 and --warm >= 0")
    report = run(args.preset, args.chunks, args.warm)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(table(report))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
