"""Where a fast-path SmolVLA chunk spends its time, op by op (torch.profiler, CPU).

Full size, random weights, the same inputs as `smolvla_fast_latency.py` (two 256 px cameras
padded to 512, 10 flow steps, one 50-action chunk). After `--warm` untimed chunks, profiles
`--chunks` chunks of one preset and prints the ops by self CPU time: total per chunk [ms], share
of the profiled time [%], and calls per chunk. Attention rows are split by input shape, so the
vision tower's (2 images, 12 heads, 1024 tokens) stand apart from the expert's. Shares are
ratios within one run, so they hold on a noisy host where absolute times do not.

Then two micro-benchmarks of the alternatives the profile suggests, at the model's shapes
(median of interleaved repeats [ms], rel. error against fp32):
- the vision attention (2 x 12 heads x 1024 tokens x 64) as SDPA against bf16 matmuls + an
  fp32 softmax;
- the expert's linears for one flow step (16 layers at 50 rows) as oneDNN packed bf16 against
  weight-only int8 (`torch.ops.aten._weight_int8pack_mm`, per-row scales).

Writes `benchmarks/results/smolvla_fast_profile.json`, with the start time and the share of CPU
time the hypervisor stole (`benchmarks/host.py`).

    .venv/bin/python benchmarks/smolvla_fast_profile.py [--preset fast-2threads] [--chunks 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from torch.profiler import ProfilerActivity, profile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from benchmarks.host import cpu_times, steal_share  # noqa: E402
from benchmarks.smolvla_fast_latency import full_size  # noqa: E402
from policy import smolvla_fast as sf  # noqa: E402
from policy.smolvla.fast.packed import linear, pack  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "smolvla_fast_profile.json"
#: ops whose rows are split by input shape (the rest are summed over shapes)
BY_SHAPE = ("aten::_scaled_dot_product_flash_attention_for_cpu",)
#: one expert layer's linears (in, out) at full size; cross layers' k/v run once per chunk
EXPERT_LINEARS = [(720, 960), (960, 720), (720, 2048), (720, 2048), (2048, 720)]
EXPERT_LAYERS, EXPERT_ROWS = 16, 50


def _timed(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """Median wall time of each fn [ms], the fns interleaved, after one untimed call each."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


def _rel(a: torch.Tensor, ref: torch.Tensor) -> float:
    return float((a.float() - ref).norm() / ref.norm())


def micro(repeats: int = 7) -> dict[str, Any]:
    """The vision attention and one step's expert linears, each two ways (see the docstring)."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 12, 1024, 64, generator=g).bfloat16() for _ in range(3))

    def attn_matmul() -> torch.Tensor:
        s = torch.matmul(q, k.transpose(-1, -2)) * 64**-0.5
        return torch.matmul(torch.softmax(s.float(), -1).bfloat16(), v)

    def attn_sdpa() -> torch.Tensor:
        return F.scaled_dot_product_attention(q, k, v)

    ref = F.scaled_dot_product_attention(q.float(), k.float(), v.float())
    attn = _timed({"sdpa": attn_sdpa, "bf16 matmuls + softmax": attn_matmul}, repeats)
    flop = 2 * 2 * 2 * 12 * 1024 * 1024 * 64  # QK^T and PV [FLOP]

    shapes = EXPERT_LINEARS * EXPERT_LAYERS
    ws = [torch.randn(n, i, generator=g) * 0.02 for i, n in shapes]
    xs = {i: torch.randn(EXPERT_ROWS, i, generator=g).bfloat16() for i in {i for i, _ in shapes}}
    packed = [pack(w.bfloat16(), EXPERT_ROWS) for w in ws]
    scales = [w.abs().amax(1) / 127 for w in ws]
    q8 = [torch.round(w / s[:, None]).to(torch.int8) for w, s in zip(ws, scales, strict=True)]
    sb = [s.bfloat16() for s in scales]

    def lin_packed() -> None:
        for (i, _), w in zip(shapes, packed, strict=True):
            linear(xs[i], w, None)

    def lin_int8() -> None:
        for (i, _), w, s in zip(shapes, q8, sb, strict=True):
            torch.ops.aten._weight_int8pack_mm(xs[i], w, s)

    lin = _timed({"packed bf16": lin_packed, "weight-only int8": lin_int8}, repeats)
    x, w0 = xs[shapes[0][0]], ws[0]
    lin_ref = x.float() @ w0.T
    weight_mb = sum(i * n for i, n in shapes) * 2 / 2**20  # bf16 [MB]
    return {
        "threads": torch.get_num_threads(),
        "vision_attention_ms": attn,
        "vision_attention_gflops": {k: flop / (ms * 1e6) for k, ms in attn.items()},
        "vision_attention_rel_error": {
            "sdpa": _rel(attn_sdpa(), ref),
            "bf16 matmuls + softmax": _rel(attn_matmul(), ref),
        },
        "expert_step_linears_ms": lin,
        "expert_step_weights_mb": weight_mb,
        "expert_step_gb_per_s": {k: weight_mb / 1024 / (ms / 1e3) for k, ms in lin.items()},
        "expert_one_linear_rel_error": {
            "packed bf16": _rel(linear(x, packed[0], None), lin_ref),
            "weight-only int8": _rel(torch.ops.aten._weight_int8pack_mm(x, q8[0], sb[0]), lin_ref),
        },
    }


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
    policy, _, batch, noise = full_size()
    handle = sf.accelerate(policy, preset)
    if handle.fast is None:
        raise SystemExit(f"{preset}: fell back to stock ({handle.fallback_reason})")
    for _ in range(warm):
        handle.predict_action_chunk(batch, noise=noise.clone())
    started, cpu0 = time.strftime("%Y-%m-%d %H:%M:%S %Z"), cpu_times()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(chunks):
            handle.predict_action_chunk(batch, noise=noise.clone())
    steal = steal_share(cpu0, cpu_times())
    del handle, policy  # the micro-benchmarks run without the model's 2.6 GB around
    return {
        "what": "self CPU time per op, full-size SmolVLA fast path, one 50-action chunk",
        "preset": preset,
        "summary": sf.get_preset(preset).summary,
        "chunks": chunks,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "started": started,
        "cpu_steal_share": steal,
        "load_avg": os.getloadavg(),
        "ops": op_rows(prof, chunks),
        "micro": micro(),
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


def micro_table(m: dict[str, Any]) -> str:
    lines = ["| what | way | ms | figure | rel. error |", "|---|---|---|---|---|"]
    for way, ms in m["vision_attention_ms"].items():
        lines.append(
            f"| vision attention | {way} | {ms:.1f} | {m['vision_attention_gflops'][way]:.0f} "
            f"GFLOP/s | {m['vision_attention_rel_error'][way]:.2%} |"
        )
    for way, ms in m["expert_step_linears_ms"].items():
        lines.append(
            f"| expert step linears ({m['expert_step_weights_mb']:.0f} MB bf16) | {way} "
            f"| {ms:.1f} | {m['expert_step_gb_per_s'][way]:.1f} GB/s of bf16 weights "
            f"| {m['expert_one_linear_rel_error'][way]:.2%} (one layer) |"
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
    print(micro_table(report["micro"]))
    print(
        f"started {report['started']}; CPU stolen by the hypervisor: "
        f"{report['cpu_steal_share']:.0%}"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
