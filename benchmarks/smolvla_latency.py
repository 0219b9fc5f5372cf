"""SmolVLA on this CPU: per-chunk inference latency and peak memory of the FULL-size
architecture, and training steps per second of the tiny and full-size models.

Inference: random weights at SmolVLM2-500M's shapes (`policy.smolvla.offline` 'full'), cameras
`top` and `wrist` at 256 x 256, a 50-step chunk, 10 flow steps, through lerobot's stock call
path (preprocessor -> `predict_action_chunk` -> postprocessor). One warm-up call, then
`--repeats` timed calls: median, min, max, IQR [s]. Peak memory: the process's resident-set
high-water mark (`VmHWM` from /proc/self/status, reset through /proc/self/clear_refs before the
timed calls), minus the resident set before them: the extra memory one inference needs [MiB];
tracemalloc would miss torch's C++ allocations.

Training: `policy.forward(batch)` (flow-matching loss) + backward + grad clip 10 + AdamW step,
as lerobot-train's `update_policy` does, on synthetic batches made by the training
preprocessor (no data loader, no video decoding), batch 4 and 8, one warm-up step then
`--train-steps` timed steps [steps/s]. Full-size training uses lerobot's defaults (frozen
vision, expert only).

Run: HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/smolvla_latency.py [--repeats 5]
Writes benchmarks/results/smolvla_latency.json. The machine may be shared: the load average
is recorded; compare ratios measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.features import ACTION, CAMERAS, STATE, image_key
from policy.smolvla.offline import (
    build_smolvlm_dir,
    make_random_policy,
    make_smolvla_config,
    predict_chunk,
)

RESULTS = Path(__file__).resolve().parent / "results" / "smolvla_latency.json"
TASK = "put the red cube in the bin"


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _images(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {c: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for c in CAMERAS}


def inference(size: str, repeats: int, cache: Path) -> dict[str, Any]:
    """Per-chunk latency [s] and peak extra memory [MiB] of one size."""
    t0 = time.perf_counter()
    cfg = make_smolvla_config(build_smolvlm_dir(size, cache), size)
    policy, pre, post = make_random_policy(cfg)
    params = sum(p.numel() for p in policy.parameters())
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    state = np.zeros(6, np.float32)
    chunk = predict_chunk(policy, pre, post, state, _images(rng), TASK)  # warm-up
    assert chunk.shape == (cfg.chunk_size, 6)
    base_kib = _rss_kib("VmRSS")
    reset = _reset_peak()
    times = []
    for _ in range(repeats):
        imgs = _images(rng)
        t = time.perf_counter()
        predict_chunk(policy, pre, post, state, imgs, TASK)
        times.append(time.perf_counter() - t)
    peak_kib = _rss_kib("VmHWM")
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {
        "size": size,
        "params_M": params / 1e6,
        "chunk_size": cfg.chunk_size,
        "flow_steps": cfg.num_steps,
        "build_s": build_s,
        "latency_median_s": statistics.median(times),
        "latency_min_s": min(times),
        "latency_max_s": max(times),
        "latency_iqr_s": q[2] - q[0],
        "latencies_s": times,
        "rss_before_MiB": base_kib / 1024,
        "peak_extra_MiB": (peak_kib - base_kib) / 1024 if reset else None,
        "peak_method": "VmHWM after clear_refs=5, minus VmRSS before" if reset else "unavailable",
    }


def _train_batch(pre: Any, b: int, chunk: int, rng: np.random.Generator) -> dict[str, Any]:
    """A preprocessed training batch of `b` random samples (joints [SO-100 units])."""
    raw: dict[str, Any] = {
        STATE: torch.randn(b, 6) * 20,
        ACTION: torch.randn(b, chunk, 6) * 20,
        "action_is_pad": torch.zeros(b, chunk, dtype=torch.bool),
        "task": [TASK] * b,
    }
    for c in CAMERAS:
        raw[image_key(c)] = torch.from_numpy(rng.random((b, 3, 256, 256), dtype=np.float32))
    return pre(raw)


def training(
    size: str,
    batch_sizes: tuple[int, ...],
    steps: int,
    cache: Path,
    on_result: Callable[[dict[str, Any]], None],
) -> None:
    """Training steps/s of one size at each batch size, each passed to `on_result`."""
    cfg = make_smolvla_config(build_smolvlm_dir(size, cache), size)
    policy, pre, _ = make_random_policy(cfg)
    policy.train()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-10)
    rng = np.random.default_rng(0)
    for b in batch_sizes:
        times = []
        for i in range(steps + 1):
            data = _train_batch(pre, b, cfg.chunk_size, rng)
            t = time.perf_counter()
            loss, _ = policy.forward(data)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 10.0)
            opt.step()
            opt.zero_grad()
            if i > 0:  # the first step is a warm-up
                times.append(time.perf_counter() - t)
        med = statistics.median(times)
        on_result(
            {
                "size": size,
                "batch_size": b,
                "trainable_M": sum(p.numel() for p in trainable) / 1e6,
                "step_median_s": med,
                "steps_per_s": 1.0 / med,
                "samples_per_s": b / med,
                "steps_s": times,
            }
        )
        print(f"  train {size} b{b}: {med:.3f} s/step", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed inference calls (default 5)")
    ap.add_argument("--train-steps", type=int, default=3, help="timed tiny steps per batch")
    ap.add_argument("--full-train-steps", type=int, default=1, help="timed full steps per batch")
    ap.add_argument("--skip-full-train", action="store_true", help="train only the tiny model")
    args = ap.parse_args()
    torch.manual_seed(0)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "loadavg_start": load0,
            "note": "shared machine: other engineers' jobs ran meanwhile",
        },
        "inference": [],
        "training": [],
        "complete": False,
    }

    def save() -> None:  # after every phase, so a killed run keeps what it measured
        result["machine"]["loadavg_end"] = os.getloadavg()
        result["wall_s"] = time.perf_counter() - t0
        RESULTS.parent.mkdir(exist_ok=True)
        RESULTS.write_text(json.dumps(result, indent=2))

    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp)
        for size in ("full", "tiny"):
            print(f"inference: {size}", flush=True)
            result["inference"].append(inference(size, args.repeats, cache))
            r = result["inference"][-1]
            print(f"  {size}: median {r['latency_median_s']:.2f} s", flush=True)
            save()
        print("training", flush=True)
        for size in ("tiny",) if args.skip_full_train else ("tiny", "full"):
            steps = args.train_steps if size == "tiny" else args.full_train_steps
            training(size, (4, 8), steps, cache, lambda r: (result["training"].append(r), save()))
    result["complete"] = True
    save()
    full, tiny = result["inference"]
    train = result["training"]
    print(f"\n{'inference':<10} {'params':>8} {'median':>8} {'min':>7} {'max':>7} {'peak+':>9}")
    for r in (full, tiny):
        peak = f"{r['peak_extra_MiB']:.0f} MiB" if r["peak_extra_MiB"] is not None else "n/a"
        print(
            f"{r['size']:<10} {r['params_M']:>7.1f}M {r['latency_median_s']:>7.2f}s "
            f"{r['latency_min_s']:>6.2f}s {r['latency_max_s']:>6.2f}s {peak:>9}"
        )
    print(f"\n{'training':<10} {'batch':>5} {'s/step':>8} {'steps/s':>8} {'samples/s':>9}")
    for r in train:
        print(
            f"{r['size']:<10} {r['batch_size']:>5} {r['step_median_s']:>8.3f} "
            f"{r['steps_per_s']:>8.2f} {r['samples_per_s']:>9.1f}"
        )
    print(
        f"\nfull/tiny inference latency: {full['latency_median_s'] / tiny['latency_median_s']:.0f}x"
    )
    print(f"wrote {RESULTS} ({result['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
