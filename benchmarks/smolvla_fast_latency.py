"""Full-size SmolVLA chunk latency on this CPU: stock fp32, stock autocast, `smolvla_fast`.

Random weights (450M, SmolVLM2-500M shapes), cameras top + wrist at 256x256 padded to 512,
one 50-action chunk, 10 flow steps. All variants run interleaved in one process (A B C ... A B
C ...), each round in a rotated order, after one untimed warm-up call each; we report the median
and spread (min..max) [s] over the rounds and the ratio of medians to stock fp32 in the same run.

- time split [s], from cheap hooks: `vision` (SigLIP tower + connector, both cameras),
  `kv_fill` (the VLM pass over the prefix), `denoise` (all expert steps), `other` (the rest).
- memory: `params_mb` (the variant's own parameter bytes; a fast copy sits next to the stock
  fp32 policy) and `peak_rss_delta_mb`, the process RSS peak during one call above the RSS
  before it, sampled from /proc/self/statm every 2 ms.
- `cpu_ratio_to_stock`: the same ratio from process CPU time (less sensitive to other
  processes taking the cores, though OpenMP spin-waits still count).
- `load_avg_per_round`: the 1-minute load average after each round (the CPU is shared: read
  the ratios with it).
- agreement: rel. error = ||a - a_stock|| / ||a_stock|| (Frobenius over the chunk) of the
  unnormalised actions against stock fp32 for the same `noise` tensor, and the max abs diff
  [SO-100 units].

- `--busy N`: N other processes spin on the cores during the timed rounds (a browser, a
  compile, another tenant): how each variant copes when it cannot have every core.

Usage: `python benchmarks/smolvla_fast_latency.py [--rounds 5] [--variants fast ...] [--busy 1]`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from benchmarks.host import cpu_times, steal_share  # noqa: E402
from policy import smolvla_fast as sf  # noqa: E402
from policy.features import CAMERAS, STATE, image_key  # noqa: E402
from policy.smolvla.offline import (  # noqa: E402
    build_smolvlm_dir,
    make_random_policy,
    make_smolvla_config,
)

OUT = ROOT / "benchmarks" / "results" / "smolvla_fast_latency.json"
PAGE = os.sysconf("SC_PAGE_SIZE")
FAST_VARIANTS = ("fast-v1", "fast", "fast-5steps", "fast-256")


class Split:
    """Accumulates vision / KV-fill / denoise time [s] of one policy via hooks and wrappers."""

    def __init__(self, policy: Any) -> None:
        self.t = {"vision": 0.0, "kv_fill": 0.0, "denoise": 0.0}
        self._t0 = 0.0
        vwe = policy.model.vlm_with_expert
        vision = vwe.vlm.model.vision_model
        vision.register_forward_pre_hook(self._start)
        vwe.vlm.model.connector.register_forward_hook(self._stop_vision)
        forward, step = vwe.forward, policy.model.denoise_step

        def timed_forward(*args: Any, **kw: Any) -> Any:
            if kw.get("inputs_embeds", [None, None])[1] is not None:
                return forward(*args, **kw)
            t0 = time.perf_counter()
            out = forward(*args, **kw)
            self.t["kv_fill"] += time.perf_counter() - t0
            return out

        def timed_step(*args: Any, **kw: Any) -> Any:
            t0 = time.perf_counter()
            out = step(*args, **kw)
            self.t["denoise"] += time.perf_counter() - t0
            return out

        vwe.forward = timed_forward
        policy.model.denoise_step = timed_step

    def _start(self, *_: Any) -> None:
        self._t0 = time.perf_counter()

    def _stop_vision(self, *_: Any) -> None:
        self.t["vision"] += time.perf_counter() - self._t0

    def take(self) -> dict[str, float]:
        out = dict(self.t)
        self.t = dict.fromkeys(self.t, 0.0)
        return out


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


class PeakRss:
    """Samples RSS every 2 ms in a thread while active; `peak - start` [bytes]."""

    def __enter__(self) -> PeakRss:
        self.start = self.peak = rss_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, rss_bytes())

    def __exit__(self, *_: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_bytes())


def make_inputs(pre: Any, chunk: int, action_dim: int) -> tuple[dict[str, Any], torch.Tensor]:
    rng = np.random.default_rng(0)
    obs: dict[str, Any] = {
        STATE: torch.tensor([0.0, -20.0, 30.0, 10.0, 0.0, 40.0]),
        "task": "pick up the red cube",
    }
    for cam in CAMERAS:
        obs[image_key(cam)] = torch.from_numpy(rng.random((3, 256, 256), dtype=np.float32))
    with torch.inference_mode():
        batch = pre(obs)
    noise = torch.randn(1, chunk, action_dim, generator=torch.Generator().manual_seed(0))
    return batch, noise


def full_size() -> tuple[Any, Any, dict[str, Any], torch.Tensor]:
    """The full-size random SmolVLA (seed 0) and its inputs: (policy, postprocessor, batch,
    noise), as every fast-path benchmark uses them."""
    config = make_smolvla_config(build_smolvlm_dir("full"), "full")
    policy, pre, post = make_random_policy(config, seed=0)
    batch, noise = make_inputs(pre, config.chunk_size, config.max_action_dim)
    return policy, post, batch, noise


def param_mb(policy: Any) -> float:
    return sf.param_bytes(policy) / 2**20  # parameters + packed oneDNN weights


def build_variants(
    policy: Any, names: list[str], autocast: bool = True
) -> dict[str, tuple[Callable[[dict[str, Any], torch.Tensor], torch.Tensor], Any, float]]:
    """name -> (call(batch, noise), the policy that runs, its warm-up/compile time [s])."""

    def stock(batch: dict[str, Any], noise: torch.Tensor, autocast: bool = False) -> torch.Tensor:
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if autocast else nullcontext()
        with ctx, torch.inference_mode():
            return policy.predict_action_chunk(dict(batch), noise=noise.clone())

    variants: dict[str, Any] = {"stock-fp32": (stock, policy, 0.0)}
    if autocast:
        variants["stock-autocast"] = (lambda b, n: stock(b, n, autocast=True), policy, 0.0)
    for name in names:
        handle = sf.accelerate(policy, name)
        if handle.fast is None:
            print(f"{name}: fell back to stock ({handle.fallback_reason}); skipped", flush=True)
            continue
        variants[name] = (
            lambda b, n, h=handle: h.predict_action_chunk(b, noise=n.clone()),
            handle,
            0.0,
        )
    return variants


class Busy:
    """`n` child processes that spin on the CPU while the block runs."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Busy:
        spin = [sys.executable, "-c", "while True: pass"]
        self.procs = [subprocess.Popen(spin) for _ in range(self.n)]
        return self

    def __exit__(self, *_: Any) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


def run(rounds: int, names: list[str], autocast: bool = True, busy: int = 0) -> dict[str, Any]:
    t_build = time.perf_counter()
    policy, post, batch, noise = full_size()
    variants = build_variants(policy, names, autocast)
    print(f"built {list(variants)} in {time.perf_counter() - t_build:.0f} s", flush=True)

    handles = {k: v[1] for k, v in variants.items() if isinstance(v[1], sf.FastHandle)}
    warm_s: dict[str, float] = {}
    for name, handle in handles.items():
        warm_s[name] = handle.warm_up(batch)
        print(f"warm-up {name}: {warm_s[name]:.1f} s", flush=True)
    splits = {
        k: Split(v[1].fast if isinstance(v[1], sf.FastHandle) else v[1])
        for k, v in variants.items()
        if k != "stock-autocast"
    }
    if autocast:
        splits["stock-autocast"] = splits["stock-fp32"]  # same policy object: shared hooks

    def actions(chunk: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return post(chunk.clone())[0].double()

    ref = actions(variants["stock-fp32"][0](batch, noise))
    agree: dict[str, dict[str, float]] = {}
    for name, (call, _, _) in variants.items():
        a = actions(call(batch, noise))  # also the untimed warm-up call
        splits[name].take()
        agree[name] = {
            "rel_error": sf.relative_error(a, ref),
            "max_abs_diff": float((a - ref).abs().max()),
        }
    times: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}  # process CPU time [s]
    split_log: dict[str, list[dict[str, float]]] = {k: [] for k in variants}
    peak: dict[str, int] = dict.fromkeys(variants, 0)
    order = list(variants)
    load_log: list[float] = []
    steal_log: list[float] = []
    load_at_start = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    cpu_at_start = cpu_times()
    with Busy(busy):
        for r in range(rounds):
            rot = order[r % len(order) :] + order[: r % len(order)]
            cpu_round = cpu_times()
            for name in rot:
                call = variants[name][0]
                with PeakRss() as mem:
                    t0, c0 = time.perf_counter(), time.process_time()
                    call(batch, noise)
                    dt = time.perf_counter() - t0
                    cpu[name].append(time.process_time() - c0)
                times[name].append(dt)
                s = splits[name].take()
                s["other"] = dt - sum(s.values())
                split_log[name].append(s)
                peak[name] = max(peak[name], mem.peak - mem.start)
            line = "  ".join(f"{k}={times[k][-1]:.2f}" for k in order)
            load_log.append(os.getloadavg()[0])
            steal_log.append(steal_share(cpu_round, cpu_times()))
            print(
                f"round {r + 1}/{rounds}: {line}  load {load_log[-1]:.1f}  "
                f"steal {steal_log[-1]:.0%}",
                flush=True,
            )
    steal = steal_share(cpu_at_start, cpu_times())
    base = statistics.median(times["stock-fp32"])
    results = {}
    for name in order:
        med = statistics.median(times[name])
        runner = variants[name][1]
        pol = runner.fast if isinstance(runner, sf.FastHandle) else runner
        results[name] = {
            "median_s": med,
            "min_s": min(times[name]),
            "max_s": max(times[name]),
            "times_s": times[name],
            "cpu_median_s": statistics.median(cpu[name]),
            "cpu_ratio_to_stock": statistics.median(cpu[name])
            / statistics.median(cpu["stock-fp32"]),
            "ratio_to_stock": med / base,
            "ratio_per_round": [
                t / s for t, s in zip(times[name], times["stock-fp32"], strict=True)
            ],
            "split_median_s": {
                k: statistics.median(s[k] for s in split_log[name]) for k in split_log[name][0]
            },
            "params_mb": param_mb(pol) if name != "stock-autocast" else param_mb(policy),
            "peak_rss_delta_mb": peak[name] / 2**20,
            "warm_up_s": warm_s.get(name, 0.0),
            "threads_at_end": ", ".join(
                c.summary() for c in getattr(runner, "thread_choosers", ())
            ),
            "preset": sf.get_preset(name).summary if name in sf.PRESETS else name,
            **agree[name],
        }
    return {
        "what": "full-size SmolVLA (random weights), top+wrist 256x256 padded to 512, 10 steps, "
        "one 50-action chunk; interleaved rounds in one process",
        "rounds": rounds,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"torch threads {torch.get_num_threads()}",
        "busy_processes": busy,
        "started": started,
        "cpu_steal_share": steal,
        "cpu_steal_share_per_round": steal_log,
        "load_avg_at_start": load_at_start,
        "load_avg_per_round": load_log,
        "load_avg_at_end": os.getloadavg(),
        "torch": torch.__version__,
        "process_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rel_error_definition": "||a - a_stock|| / ||a_stock|| over the unnormalised chunk",
        "results": results,
    }


def table(report: dict[str, Any]) -> str:
    rows = [
        "| variant | median [s] | min..max [s] | ratio | vision | kv fill | denoise | other "
        "| params [MB] | peak RSS delta [MB] | rel. error | max abs diff |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in report["results"].items():
        s = r["split_median_s"]
        rows.append(
            f"| {name} | {r['median_s']:.2f} | {r['min_s']:.2f}..{r['max_s']:.2f} "
            f"| {r['ratio_to_stock']:.2f} | {s['vision']:.2f} | {s['kv_fill']:.2f} "
            f"| {s['denoise']:.2f} | {s['other']:.2f} | {r['params_mb']:.0f} "
            f"| {r['peak_rss_delta_mb']:.0f} | {r['rel_error']:.2%} | {r['max_abs_diff']:.3g} |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--variants", nargs="*", default=list(FAST_VARIANTS))
    ap.add_argument("--no-autocast", action="store_true", help="skip the stock-autocast row")
    ap.add_argument("--busy", type=int, default=0, help="spinning processes during the rounds")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    report = run(args.rounds, list(args.variants), not args.no_autocast, args.busy)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(table(report))
    print(
        f"started {report['started']}; CPU stolen by the hypervisor during the rounds: "
        f"{report['cpu_steal_share']:.0%}"
    )
    for name, r in report["results"].items():
        if r["threads_at_end"]:
            print(f"{name}: {r['threads_at_end']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
