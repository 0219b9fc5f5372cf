"""Does the app's async action queue run dry during an instruction, driven by SmolVLA on this CPU?

Runs the app's own pieces without a browser, wired as `app.ui.playground.Playground` wires them:
`TabletopEnv` + `SimThread` (the 30 Hz control tick) + a `JointTargetDriver` that holds the arm
between runs + `PolicyRuntime` (its `ThreadWorker`, which renders both cameras itself with
`app.runtime.observe.SnapshotCameras`, and `AsyncController` at threshold g) + the UI `CameraFeed`
(`--ui-camera-hz`, 4 Hz as `ServeConfig.camera_hz`; 0 = off), which shows the frames the
policy's worker rendered, as the app does (`--ui-view separate`: renders its own as well, the
app before it shared them). The checkpoint is a SmolVLA with
random weights, built once and cached (`policy.smolvla.backend.random_checkpoint`): `--size
full` (SmolVLM2-500M shapes) or `--size tiny` (quick development runs); or `--size starter`,
the trained `small` policy `serve --policy starter` runs.

For each `--inference` name (`stock`: lerobot's own path, or a preset of
`policy.smolvla.fast.accelerate.PRESETS`), repeated `--repeats` times in alternation (A B A B ...):
load the checkpoint, wait until the fast path serves (the warm-up [s]), reset the scene to
`--seed`, run `--instruction` for `--seconds` of wall time, hold the arm, free the policy. Reported
per preset:

- chunk latency [s]: observation taken on the sim thread -> chunk ready on the worker thread
  (`AsyncController.latencies_s`, measured by the `ThreadWorker`; the controller sees it at the
  next tick, up to 1/30 s later): median, p95, max; split into `render` (the worker's Prepare
  hook: both cameras; the feed's `on_frame` here shows nothing, so no JPEG encoding) and
  `inference` (`policy.infer`), timed by wrappers this script puts
  around the runtime's own worker hooks;
- the steady-state limit: with one worker and g >= 0.5 the queue never runs dry only if a chunk
  takes <= min(floor(g H), H / 2) / 30 Hz (H = 50: 0.83 s), next to the idle share
  `policy.runtime.limits.predicted_idle_fraction` predicts at the median latency;
- `ControllerStatus`: idle ticks (queue empty after the first chunk), startup ticks, actions
  executed, chunks received, errors; idle % = idle / (executed + idle);
- `SimThread.stats()`: late ticks, tick rate [Hz];
- the 1-, 5- and 15-minute load averages before and after each run and the process RSS [MB].

The machine is shared and noisy: compare presets only by ratios within one run.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/app_queue.py \
        [--size full|tiny] [--inference stock fast fast-5steps] [--seconds 60] [--g 0.7] \
        [--repeats 1] [--out benchmarks/results/app_queue.json]

Writes a markdown table to stdout and JSON to `benchmarks/results/app_queue.json`; exits 1
(after writing) if a policy or the sim reported an error.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks.host
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from app.runtime.drivers import JointTargetDriver  # noqa: E402
from app.runtime.policy_runtime import PolicyRuntime  # noqa: E402
from app.runtime.sim_thread import Call, Reset, SimEvent, SimThread  # noqa: E402
from app.ui.camera_feed import CameraFeed  # noqa: E402
from benchmarks.host import cpu_times, steal_share  # noqa: E402
from policy.expert.instructions import parse_instruction  # noqa: E402
from policy.runtime.controller import AsyncConfig  # noqa: E402
from policy.runtime.limits import predicted_idle_fraction  # noqa: E402
from policy.runtime.workers import ContinuingPolicy, Prepare, ThreadWorker  # noqa: E402
from policy.smolvla.backend import SmolVLABackend, load_policy_spec, random_checkpoint  # noqa: E402
from policy.smolvla.fast.accelerate import PRESETS  # noqa: E402
from policy.types import ActionChunk, Observation, Policy  # noqa: E402
from scenes.env import TabletopEnv  # noqa: E402
from scenes.tabletop import CONTROL_HZ  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "app_queue.json"
Timings = list[dict[str, float]]  # one entry per worker request, in order; values [s]


class TimedPrepare:
    """The worker's Prepare hook (camera rendering), timed: appends {"render_s"} per request."""

    def __init__(self, prepare: Prepare, log: Timings) -> None:
        self.prepare, self.log = prepare, log

    def __call__(self, obs: Observation, context: Any) -> Observation:
        t0 = time.perf_counter()
        out = self.prepare(obs, context)
        self.log.append({"render_s": time.perf_counter() - t0})
        return out

    def close(self) -> None:  # the worker calls it on its own thread (frees the GL context)
        close = getattr(self.prepare, "close", None)
        if callable(close):
            close()


class TimedPolicy:
    """The worker's policy, timed: adds `infer_s` and the chunk's own timings to the entry the
    same request's `TimedPrepare` appended."""

    def __init__(self, policy: Policy, log: Timings) -> None:
        self.policy, self.log = policy, log
        self.name, self.chunk_size = policy.name, policy.chunk_size
        self.cameras, self.needs_cubes = policy.cameras, policy.needs_cubes

    def infer(self, obs: Observation) -> ActionChunk:
        return self._timed(lambda: self.policy.infer(obs))

    def infer_after(self, obs: Observation, queued: np.ndarray) -> ActionChunk:
        """As the worker calls it on a `ContinuingPolicy`; a plain `infer` for one that is not."""
        if isinstance(self.policy, ContinuingPolicy):
            inner = self.policy
            return self._timed(lambda: inner.infer_after(obs, queued))
        return self.infer(obs)

    def _timed(self, call: Callable[[], ActionChunk]) -> ActionChunk:
        t0 = time.perf_counter()
        chunk = call()
        entry = {"infer_s": time.perf_counter() - t0}
        entry.update({f"{k}_s": v for k, v in chunk.timings.items()})
        self.log[-1].update(entry)
        return chunk

    def reset(self) -> None:
        self.policy.reset()


class TimedRuntime(PolicyRuntime):
    """`PolicyRuntime` whose own worker has its Prepare hook and policy wrapped for timing."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.timings: Timings = []
        super().__init__(*args, **kwargs)

    def _make_worker(self, policy: Policy) -> ThreadWorker:
        worker = super()._make_worker(policy)
        # Before any request: the worker reads both when a request arrives.
        if worker._prepare is None:
            raise RuntimeError("the runtime's worker has no Prepare hook to time")
        worker._prepare = TimedPrepare(worker._prepare, self.timings)
        worker.policy = TimedPolicy(worker.policy, self.timings)
        return worker


def load_backend(spec: str, env: TabletopEnv, fast: str | None) -> SmolVLABackend:
    policy = load_policy_spec(spec, env.model, fast=fast)
    if not isinstance(policy, SmolVLABackend):
        raise TypeError(f"{spec!r} loaded as {type(policy).__name__}, not a SmolVLABackend")
    return policy


def on_sim_thread(sim: SimThread, timeout_s: float = 10.0) -> None:
    """Block until the sim thread has applied every command submitted so far."""
    done = threading.Event()
    sim.submit(Call(lambda env: done.set()))
    if not done.wait(timeout_s):
        raise RuntimeError(f"the sim thread did not answer within {timeout_s} s: {sim.error!r}")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def run_one(
    name: str,
    spec: str,
    env: TabletopEnv,
    sim: SimThread,
    hold: JointTargetDriver,
    events: list[SimEvent],
    args: argparse.Namespace,
    feed: CameraFeed | None,
    active: list[PolicyRuntime],
) -> dict[str, Any]:
    """Load `name`, run the instruction for `args.seconds`, free the policy; one run's numbers."""
    load_before, rss_before, cpu_before = os.getloadavg(), rss_mb(), cpu_times()
    fast = None if name == "stock" else name
    t0 = time.perf_counter()
    backend = load_backend(spec, env, fast)
    load_s = time.perf_counter() - t0
    warm_wait_s = None
    if fast is not None:
        if not backend.fast.wait(args.warm_up_timeout):
            raise RuntimeError(f"{name}: the fast path does not serve: {backend.speed_status()}")
        warm_wait_s = time.perf_counter() - t0 - load_s
    speed = backend.speed_status()
    print(f"  {name}: loaded in {load_s:.1f} s, serving {speed}", flush=True)
    on_images = feed.show if feed is not None and args.ui_view == "shared" else None
    runtime = TimedRuntime(
        env.model,
        backend,
        AsyncConfig(threshold=args.g, aggregate=args.aggregate),
        on_images=on_images,
    )
    active[:] = [runtime]  # the feed's `running()`, as Playground wires it
    h = backend.chunk_size

    sim.set_driver(hold)
    sim.submit(Reset(args.seed))  # hold.on_reset: the arm holds the home pose
    on_sim_thread(sim)
    n_events = len(events)
    s0 = sim.stats()
    runtime.run(args.instruction)  # as the panel's Run button: runtime.run, then the driver
    sim.set_driver(runtime.driver)
    t_run = time.perf_counter()
    while (left := args.seconds - (time.perf_counter() - t_run)) > 0:
        time.sleep(min(0.5, left))
        if not sim.is_alive():
            raise RuntimeError(f"the sim thread died: {sim.error!r}")
    hold.set(sim.latest().target)  # as Playground.take_over, but read the status first
    sim.set_driver(hold)
    on_sim_thread(sim)  # no controller step after this
    wall = time.perf_counter() - t_run
    st, s1 = runtime.status(), sim.stats()
    lat = list(runtime.controller.latencies_s)  # [s]
    runtime.stop()
    if not runtime.worker.wait_idle(args.warm_up_timeout):  # a chunk in flight would load the CPU
        raise RuntimeError(f"{name}: the worker is still computing after {args.warm_up_timeout} s")
    timings = [t for t in runtime.timings if "infer_s" in t]
    switch_warm_up_s = backend.fast.warm_up_s  # [s] build + warm-up + check, its own clock
    threads = backend.fast.thread_summary()
    if threads:
        print(f"  {name}: {threads}", flush=True)
    active.clear()
    runtime.close()
    del runtime, backend
    gc.collect()

    ticks = s1.ticks - s0.ticks
    after_first = st.actions_executed + st.idle_ticks
    med = pct(lat, 50)
    return {
        "inference": name,
        "speed_status": speed,
        "threads_at_end": threads,
        "chunk_size": h,
        "load_s": load_s,
        "warm_up_wait_s": warm_wait_s,  # [s] load returned -> fast path serving
        "fast_switch_warm_up_s": switch_warm_up_s,
        "wall_s": wall,
        "state": st.state,
        "error": st.error,
        "errors": st.errors,
        "idle_ticks": st.idle_ticks,
        "startup_ticks": st.startup_ticks,
        "idle_pct": 100.0 * st.idle_ticks / after_first if after_first else math.nan,
        "actions_executed": st.actions_executed,
        "actions_per_s": st.actions_executed / wall,
        "chunks_received": st.chunks_received,
        "stale_dropped": st.stale_dropped,
        "results_ignored": st.results_ignored,
        "latencies_s": lat,
        "latency_median_s": med,
        "latency_p95_s": pct(lat, 95),
        "latency_max_s": max(lat) if lat else math.nan,
        "latency_first_s": lat[0] if lat else math.nan,
        "predicted_idle_pct_at_median": 100.0 * predicted_idle_fraction(med, args.g, h, CONTROL_HZ)
        if lat
        else math.nan,
        "render_s": [t["render_s"] for t in timings],
        "infer_s": [t["infer_s"] for t in timings],
        "vision_s": [t.get("vision_s", math.nan) for t in timings],
        "model_s": [t.get("model_s", math.nan) for t in timings],
        "ticks": ticks,
        "late_ticks": s1.late_ticks - s0.late_ticks,
        "tick_rate_hz": ticks / wall,
        "tick_ms_p95": s1.tick_ms_p95,
        "sim_events": [f"{e.level}: {e.text}" for e in events[n_events:]],
        "load_avg_before": load_before,
        "load_avg_after": os.getloadavg(),
        "cpu_steal_share": steal_share(cpu_before, cpu_times()),
        "rss_mb_before": rss_before,
        "rss_mb_after": rss_mb(),
    }


def summarise(runs: list[dict[str, Any]], limit_s: float) -> dict[str, Any]:
    """One preset's runs pooled: chunk samples concatenated, counters summed."""
    lat = [x for r in runs for x in r["latencies_s"]]
    render = [x for r in runs for x in r["render_s"]]
    infer = [x for r in runs for x in r["infer_s"]]
    idle = sum(r["idle_ticks"] for r in runs)
    after_first = sum(r["actions_executed"] + r["idle_ticks"] for r in runs)
    warm = [r["warm_up_wait_s"] for r in runs if r["warm_up_wait_s"] is not None]
    return {
        "runs": len(runs),
        "chunks": len(lat),
        "latency_median_s": pct(lat, 50),
        "latency_p95_s": pct(lat, 95),
        "latency_max_s": max(lat) if lat else math.nan,
        "median_over_limit": pct(lat, 50) / limit_s,
        "render_median_s": pct(render, 50),
        "infer_median_s": pct(infer, 50),
        "idle_ticks": idle,
        "startup_ticks": sum(r["startup_ticks"] for r in runs),
        "idle_pct": 100.0 * idle / after_first if after_first else math.nan,
        "actions_executed": sum(r["actions_executed"] for r in runs),
        "errors": sum(r["errors"] for r in runs),
        "ticks": sum(r["ticks"] for r in runs),
        "late_ticks": sum(r["late_ticks"] for r in runs),
        "tick_rate_hz": sum(r["ticks"] for r in runs) / sum(r["wall_s"] for r in runs),
        "warm_up_median_s": float(np.median(warm)) if warm else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--size",
        choices=("full", "tiny", "starter"),
        default="full",
        help="random SmolVLA (full, tiny) or the shipped starter policy (trained weights)",
    )
    ap.add_argument(
        "--inference",
        nargs="+",
        default=["stock", "fast", "fast-5steps"],
        help=f"stock and/or presets of policy.smolvla_fast.PRESETS: {', '.join(PRESETS)}",
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="wall time per instruction [s]")
    ap.add_argument("--g", type=float, default=0.7, help="request threshold g (queue / H <= g)")
    ap.add_argument(
        "--aggregate",
        default="weighted_average",
        help="how an arriving chunk merges with the queue's overlap (the Async panel's choice)",
    )
    ap.add_argument("--repeats", type=int, default=1, help="runs per preset, alternating")
    ap.add_argument("--instruction", default="put the red cube in the bin")
    ap.add_argument("--seed", type=int, default=0, help="scene seed of every run")
    ap.add_argument("--ui-camera-hz", type=float, default=4.0, help="UI camera feed [Hz]; 0 off")
    ap.add_argument(
        "--ui-view",
        choices=("shared", "separate"),
        default="shared",
        help="shared (the app's way): the feed shows the frames the policy's worker rendered "
        "and pauses its own renders; separate: the feed renders on its own as well",
    )
    ap.add_argument("--warm-up-timeout", type=float, default=900.0, help="[s]")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    unknown = [n for n in args.inference if n not in PRESETS]
    if unknown:
        ap.error(f"unknown --inference {unknown}; choose from {', '.join(PRESETS)}")
    if args.seconds <= 0 or args.repeats < 1:
        ap.error("need --seconds > 0 and --repeats >= 1")
    try:
        AsyncConfig(threshold=args.g, aggregate=args.aggregate)
        parse_instruction(args.instruction)  # one the scene's tasks can act on
    except ValueError as e:
        ap.error(str(e))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    if args.size == "starter":
        spec = "starter"  # the trained `small` SmolVLA shipped in policy/smolvla/starter_model
    elif args.size == "tiny":
        spec = "tiny"
    else:
        spec = str(random_checkpoint(args.size))  # built once, before timing anything
    env = TabletopEnv()
    env.reset(args.seed)
    events: list[SimEvent] = []

    def on_event(e: SimEvent) -> None:
        events.append(e)
        print(f"sim {e.level}: {e.text}", file=sys.stderr, flush=True)

    sim = SimThread(env, on_event=on_event)
    hold = JointTargetDriver()
    sim.set_driver(hold)
    feed_errors: list[str] = []
    feed = None
    active: list[PolicyRuntime] = []
    if args.ui_camera_hz > 0:
        feed = CameraFeed(
            env.model, sim, on_frame=lambda images: None, on_error=feed_errors.append,
            rate_hz=args.ui_camera_hz,
            running=lambda: bool(active) and active[0].status().state == "running",
        )  # fmt: skip
    sim.start()
    if feed is not None:
        feed.start()
    load_at_start = os.getloadavg()
    runs: list[dict[str, Any]] = []
    try:
        for k in range(args.repeats):
            print(f"repeat {k + 1}/{args.repeats}", flush=True)
            for name in args.inference:
                run = run_one(name, spec, env, sim, hold, events, args, feed, active)
                runs.append({"repeat": k, **run})
    finally:
        if feed is not None:
            feed.stop()
        sim.stop()
        sim.join(2.0)

    h = runs[0]["chunk_size"]
    limit_s = min(math.floor(args.g * h + 1e-9), h // 2) / CONTROL_HZ  # [s]
    summary = {
        n: summarise([r for r in runs if r["inference"] == n], limit_s) for n in args.inference
    }
    print(
        f"\nmachine: {os.cpu_count()} cpus, torch {torch.get_num_threads()} threads, load avg "
        f"{load_at_start[0]:.1f} -> {os.getloadavg()[0]:.1f}; {args.size} SmolVLA, H = {h}, "
        f"g = {args.g} {args.aggregate}, {args.seconds:g} s x {args.repeats}, '{args.instruction}'"
    )
    print(
        f"queue stays full only if a chunk takes <= {limit_s:.2f} s (min(floor(gH), H/2) / 30 Hz)"
    )
    print(
        "| inference | chunk latency median [s] (/ limit) | p95 [s] | max [s] | render [s] "
        "| infer [s] | idle ticks | idle % (predicted) | startup ticks | late ticks / ticks "
        "| chunks | errors | warm-up [s] |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    for n, s in summary.items():
        pred = [r["predicted_idle_pct_at_median"] for r in runs if r["inference"] == n]
        warm = "-" if s["warm_up_median_s"] is None else f"{s['warm_up_median_s']:.1f}"
        print(
            f"| {n} | {s['latency_median_s']:.3f} ({s['median_over_limit']:.2f}x) "
            f"| {s['latency_p95_s']:.3f} | {s['latency_max_s']:.3f} | {s['render_median_s']:.3f} "
            f"| {s['infer_median_s']:.3f} | {s['idle_ticks']} | {s['idle_pct']:.1f} "
            f"({float(np.median(pred)):.1f}) | {s['startup_ticks']} "
            f"| {s['late_ticks']} / {s['ticks']} | {s['chunks']} | {s['errors']} | {warm} |"
        )
    print(
        f"tick rate [Hz]: {', '.join(f'{n} {s["tick_rate_hz"]:.2f}' for n, s in summary.items())}"
    )
    stolen = ", ".join(f"{r['inference']} {r['cpu_steal_share']:.0%}" for r in runs)
    print(f"CPU stolen by the hypervisor per run: {stolen}")
    meta = {
        "what": "app loop (SimThread + PolicyRuntime + CameraFeed) driven by "
        + ("the trained starter" if args.size == "starter" else "a random-weight")
        + " SmolVLA for a fixed wall time",
        "size": args.size,
        "checkpoint": spec,
        "instruction": args.instruction,
        "g": args.g,
        "aggregate": args.aggregate,
        "seconds": args.seconds,
        "repeats": args.repeats,
        "seed": args.seed,
        "ui_camera_hz": args.ui_camera_hz,
        "ui_view": args.ui_view,
        "control_hz": CONTROL_HZ,
        "chunk_size": h,
        "limit_s": limit_s,
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "load_avg_at_start": load_at_start,
        "load_avg_at_end": os.getloadavg(),
        "ui_camera_feed_errors": feed_errors,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "summary": summary, "runs": runs}, indent=1))
    print("wrote", args.out)
    failed = [r for r in runs if r["errors"] or any(e.startswith("error") for e in r["sim_events"])]
    for r in failed:
        print(f"{r['inference']}: {r['errors']} policy errors, last: {r['error']}; sim: "
              f"{r['sim_events']}", file=sys.stderr)  # fmt: skip
    if feed_errors:
        print(f"UI camera feed errors: {feed_errors}", file=sys.stderr)
    if failed or feed_errors:
        sys.exit(1)


if __name__ == "__main__":
    main()
