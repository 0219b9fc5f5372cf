"""Our async client against lerobot 0.6.1's own client, on the same lerobot server (issue 4).

The same work for both: lerobot's real `PolicyServer` (gRPC, a subprocess per latency) serves
the tiny random SmolVLA built offline (`tiny_checkpoint`); the robot is `policy.bridge.simso100.
SimSO100` (our MuJoCo tabletop as a lerobot `Robot`, SO-100 units, 2 x 256 px camera frames);
H = 50 actions per chunk, 30 fps, threshold g = 0.7 (lerobot's `chunk_size_threshold`),
`weighted_average` merging, both paced by lerobot's rule (sleep 1/fps minus the loop's time).

- theirs: `lerobot.async_inference.robot_client.RobotClient`, unchanged but for counters
  (a subclass that counts control-loop ticks, empty-queue ticks, observations and chunks);
- ours: `policy.runtime.controller.AsyncController` + `ThreadWorker` + `policy.bridge.remote.
  LeRobotRemotePolicy` (one observation per request, `must_go`), in the same kind of loop.

Compute latency L: the server subprocess subclasses `PolicyServer` and pads
`_predict_action_chunk` (raw observation -> preprocessor -> `predict_action_chunk` ->
postprocessor) with a sleep up to L seconds of wall time (L = 0: the tiny model's own compute).
lerobot's `inference_latency` is set to 0: it does not emulate latency (it sleeps out the rest
of a `GetActions` call, whose time includes the wait for an observation).

Per run, counted from the first executed action for `--seconds` of wall time: control ticks,
idle ticks (the queue empty), actions executed per second, chunks, observations sent, the chunk
latency (observation captured -> chunk on the client), next to the single-worker limit
(`policy.runtime.limits`) at the measured latency. Runs alternate ours, theirs at each latency.

    .venv/bin/python benchmarks/async_lerobot.py [--seconds 25] [--latencies 0 0.3 0.8 1.2 1.5]

Writes benchmarks/results/async_lerobot.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

FPS = 30
H = 50
G = 0.7
AGGREGATE = "weighted_average"
LATENCIES_S = (0.0, 0.3, 0.8, 1.2, 1.5)
TASK = "put the red cube in the bin"
CAMERAS = ("top", "wrist")
WARM_UP_CALLS = 4  # chunks predicted before the first run at each latency
START_TIMEOUT_S = 180.0  # server start, policy load, first chunk
RESULTS = Path(__file__).resolve().parent / "results" / "async_lerobot.json"


# ---- the server (its own process) ------------------------------------------------------------
def serve(port: int, latency_s: float, timing_log: Path) -> None:
    """lerobot's `PolicyServer` with chunk prediction padded to `latency_s` [s] of wall time;
    one JSON line per chunk to `timing_log`: when it finished, compute and padded time [s]."""
    from concurrent import futures

    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2_grpc

    log_file = timing_log.open("a", buffering=1)

    class PaddedPolicyServer(PolicyServer):
        def _predict_action_chunk(self, observation_t):
            t0 = time.perf_counter()
            chunk = super()._predict_action_chunk(observation_t)
            compute_s = time.perf_counter() - t0
            time.sleep(max(0.0, latency_s - compute_s))
            total_s = time.perf_counter() - t0
            line = {"t": time.time(), "compute_s": compute_s, "total_s": total_s}
            log_file.write(json.dumps(line) + "\n")
            return chunk

    config = PolicyServerConfig(host="127.0.0.1", port=port, fps=FPS, inference_latency=0.0)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(PaddedPolicyServer(config), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """`serve` in a subprocess on a free loopback port (context manager)."""

    def __init__(self, latency_s: float, workdir: Path) -> None:
        self.latency_s = latency_s
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.timing_log = workdir / f"server_timing_{latency_s:g}.jsonl"
        self.stdout = workdir / f"server_{latency_s:g}.log"
        self._workdir = workdir
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> ServerProcess:
        cmd = [sys.executable, __file__, "--serve", str(self.port), str(self.latency_s)]
        cmd += ["--timing-log", str(self.timing_log)]
        # one torch thread: on 2 shared cores, two OpenMP threads stall the tiny model for
        # seconds whenever another process holds a core
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        with self.stdout.open("w") as out:  # lerobot's loggers write logs/ into the cwd
            self._proc = subprocess.Popen(
                cmd, cwd=self._workdir, env=env, stdout=out, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"the policy server exited; see {self.stdout}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return self
            time.sleep(0.3)
        raise TimeoutError(f"no policy server on {self.address} after {START_TIMEOUT_S} s")

    def chunk_timings(self, t_from: float, t_to: float) -> list[dict]:
        """The server's per-chunk timings finished between the two `time.time()` stamps."""
        if not self.timing_log.is_file():
            return []
        lines = [json.loads(x) for x in self.timing_log.read_text().splitlines() if x]
        return [x for x in lines if t_from <= x["t"] <= t_to]

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait(timeout=20)


# ---- one run's numbers -----------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    client: str  # "ours" | "lerobot"
    latency_s: float  # [s] added compute latency L (padding target)
    seconds: float  # [s] wall time measured, from the first executed action
    ticks: int  # control-loop ticks in the window
    idle_ticks: int  # ticks with an empty queue
    actions: int  # actions executed
    actions_per_s: float  # [1/s]
    chunks: int  # chunks received
    observations_sent: int
    chunk_latency_s: float  # [s] mean, observation captured -> chunk on the client
    server_compute_s: float  # [s] mean unpadded `_predict_action_chunk` time
    predicted_actions_per_s: float  # [1/s] single-worker limit at chunk_latency_s
    predicted_idle_ticks: int  # same limit, this run's length
    unstable_resets: int  # physics blow-ups (the env reset itself)


def _summarise(
    client: str, latency_s: float, server: ServerProcess, counts: dict, latencies: list[float]
) -> Run:
    from policy.runtime.limits import predicted_actions_per_s, predicted_idle_ticks

    seconds = counts["t_end"] - counts["t_first"]
    lat = float(np.mean(latencies)) if latencies else float("nan")
    timings = server.chunk_timings(counts["wall_first"], counts["wall_end"])
    compute = float(np.mean([x["compute_s"] for x in timings])) if timings else float("nan")
    ok = np.isfinite(lat)
    return Run(
        client=client,
        latency_s=latency_s,
        seconds=round(seconds, 3),
        ticks=counts["ticks"],
        idle_ticks=counts["idle"],
        actions=counts["actions"],
        actions_per_s=counts["actions"] / seconds,
        chunks=counts["chunks"],
        observations_sent=counts["observations"],
        chunk_latency_s=lat,
        server_compute_s=compute,
        predicted_actions_per_s=predicted_actions_per_s(lat, G, H, FPS) if ok else float("nan"),
        predicted_idle_ticks=predicted_idle_ticks(counts["actions"], lat, G, H, FPS) if ok else -1,
        unstable_resets=counts["resets"],
    )


def _new_counts() -> dict:
    keys = ("ticks", "idle", "actions", "chunks", "observations", "resets")
    return dict.fromkeys(keys, 0) | {"t_first": None}


def _wait_first(counts: dict, what: str) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while counts["t_first"] is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: no action executed within {START_TIMEOUT_S} s")
        time.sleep(0.05)


# ---- theirs: lerobot's RobotClient -----------------------------------------------------------
def run_lerobot(server: ServerProcess, pretrained: Path, seconds: float) -> Run:
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    from policy.bridge.simso100 import SimSO100Config

    counts, latencies = _new_counts(), []

    class CountingRobotClient(RobotClient):
        """lerobot's client, unchanged but for counters. `control_loop` calls
        `actions_available` once per tick, then `control_loop_action` if it said yes."""

        def actions_available(self) -> bool:
            available = super().actions_available()
            if available and counts["t_first"] is None:
                counts["t_first"], counts["wall_first"] = time.perf_counter(), time.time()
            if counts["t_first"] is not None and "t_end" not in counts:
                counts["ticks"] += 1
                counts["idle"] += not available
            return available

        def control_loop_action(self, verbose: bool = False):
            out = super().control_loop_action(verbose)
            if "t_end" not in counts:
                counts["actions"] += 1
            return out

        def send_observation(self, obs) -> bool:
            if counts["t_first"] is not None and "t_end" not in counts:
                counts["observations"] += 1
            return super().send_observation(obs)

        def _aggregate_action_queues(self, incoming_actions, aggregate_fn=None) -> None:
            if incoming_actions and counts["t_first"] is not None and "t_end" not in counts:
                counts["chunks"] += 1  # TimedAction stamps start at the observation's capture
                latencies.append(time.time() - incoming_actions[0].get_timestamp())
            super()._aggregate_action_queues(incoming_actions, aggregate_fn)

    config = RobotClientConfig(
        policy_type="smolvla",
        pretrained_name_or_path=str(pretrained),
        robot=SimSO100Config(cameras=CAMERAS),
        actions_per_chunk=H,
        task=TASK,
        server_address=server.address,
        chunk_size_threshold=G,
        fps=FPS,
        aggregate_fn_name=AGGREGATE,
    )
    client = CountingRobotClient(config)
    if not client.start():
        raise RuntimeError(f"lerobot's RobotClient could not start against {server.address}")
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    control = threading.Thread(target=client.control_loop, args=(TASK,), daemon=True)
    receiver.start()
    control.start()
    try:
        _wait_first(counts, "lerobot's client")
        time.sleep(max(0.0, counts["t_first"] + seconds - time.perf_counter()))
        counts["t_end"], counts["wall_end"] = time.perf_counter(), time.time()
        counts["resets"] = client.robot.unstable_resets
    finally:
        client.shutdown_event.set()
        control.join(timeout=5)
        client.stop()
        receiver.join(timeout=5)
    return _summarise("lerobot", server.latency_s, server, counts, latencies)


# ---- ours: AsyncController + ThreadWorker + LeRobotRemotePolicy ------------------------------
def run_ours(server: ServerProcess, pretrained: Path, seconds: float) -> Run:
    from policy.bridge.remote import LeRobotRemotePolicy
    from policy.bridge.simso100 import SimSO100, SimSO100Config
    from policy.runtime.controller import AsyncConfig, AsyncController
    from policy.runtime.workers import ThreadWorker
    from policy.types import Observation
    from scenes.so100 import FEATURE_NAMES

    counts = _new_counts()
    robot = SimSO100(SimSO100Config(cameras=CAMERAS))
    robot.connect()
    remote = LeRobotRemotePolicy(server.address, str(pretrained), chunk_size=H, cameras=CAMERAS)
    worker = ThreadWorker(remote)
    controller = AsyncController(worker, H, AsyncConfig(threshold=G, aggregate=AGGREGATE))
    dt = 1.0 / FPS
    tick, first_chunk = 0, 0

    def observe(task: str) -> Observation:
        raw = robot.get_observation()
        state = np.array([raw[name] for name in FEATURE_NAMES])  # (6,) SO-100 units
        return Observation(tick, state, task, {cam: raw[cam] for cam in CAMERAS})

    try:
        controller.start(TASK)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:  # lerobot's pacing: sleep 1/fps minus the loop's own time
            t_loop = time.perf_counter()
            if counts["t_first"] is not None and t_loop >= counts["t_first"] + seconds:
                break
            if counts["t_first"] is None and time.monotonic() > deadline:
                raise TimeoutError(f"our client: no action within {START_TIMEOUT_S} s")
            action = controller.step(tick, observe)
            if action is not None and counts["t_first"] is None:
                counts["t_first"], counts["wall_first"] = t_loop, time.time()
                first_chunk = controller.status().chunks_received
            if counts["t_first"] is not None:
                counts["ticks"] += 1
                counts["idle"] += action is None
            if action is not None:
                robot.send_action(dict(zip(FEATURE_NAMES, action, strict=True)))
                counts["actions"] += 1
            tick += 1
            time.sleep(max(0.0, dt - (time.perf_counter() - t_loop)))
        counts["t_end"], counts["wall_end"] = time.perf_counter(), time.time()
        status = controller.status()
        if status.errors:
            raise RuntimeError(f"our client's policy failed: {status.error}")
        counts["chunks"] = status.chunks_received - first_chunk
        # one observation per request: the chunks received plus the one still in flight
        counts["observations"] = counts["chunks"] + int(status.in_flight)
        latencies = list(controller.latencies_s[first_chunk:])
        counts["resets"] = robot.unstable_resets
    finally:
        controller.stop()
        worker.close(timeout_s=server.latency_s + 5)
        remote.close()
        robot.disconnect()
    return _summarise("ours", server.latency_s, server, counts, latencies)


def warm_up(server: ServerProcess, pretrained: Path, calls: int = WARM_UP_CALLS) -> None:
    """Load the policy on the server and run it a few times: a fresh server's first chunks
    are slow, and would otherwise land in the first run measured."""
    from policy.bridge.remote import LeRobotRemotePolicy
    from policy.bridge.simso100 import SimSO100, SimSO100Config
    from policy.types import Observation
    from scenes.so100 import FEATURE_NAMES

    robot = SimSO100(SimSO100Config(cameras=CAMERAS))
    robot.connect()
    remote = LeRobotRemotePolicy(server.address, str(pretrained), chunk_size=H, cameras=CAMERAS)
    try:
        for k in range(calls):
            raw = robot.get_observation()
            state = np.array([raw[name] for name in FEATURE_NAMES])  # (6,) SO-100 units
            remote.infer(Observation(k, state, TASK, {cam: raw[cam] for cam in CAMERAS}))
    finally:
        remote.close()
        robot.disconnect()


# ---- the sweep -------------------------------------------------------------------------------
def _table(runs: list[Run]) -> str:
    head = (
        "| L [s] | client | actions/s | limit | idle ticks | limit | ticks/s | chunks "
        "| obs sent | chunk latency [s] | ours/theirs |"
    )
    rows = [head, "|" + "---|" * 11]
    theirs = {}
    for r in runs:
        if r.client == "lerobot":
            theirs.setdefault(r.latency_s, []).append(r.actions_per_s)
    for r in runs:
        ratio = ""
        if r.client == "ours" and theirs.get(r.latency_s):
            ratio = f"{r.actions_per_s / np.mean(theirs[r.latency_s]):.3f}"
        rows.append(
            f"| {r.latency_s:g} | {r.client} | {r.actions_per_s:.2f} "
            f"| {r.predicted_actions_per_s:.2f} | {r.idle_ticks} | {r.predicted_idle_ticks} "
            f"| {r.ticks / r.seconds:.2f} | {r.chunks} | {r.observations_sent} "
            f"| {r.chunk_latency_s:.3f} | {ratio} |"
        )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=25.0, help="wall time per run [s]")
    parser.add_argument("--latencies", type=float, nargs="+", default=list(LATENCIES_S))
    parser.add_argument("--repeats", type=int, default=1, help="ours/theirs pairs per latency")
    parser.add_argument("--serve", nargs=2, metavar=("PORT", "LATENCY_S"), help=argparse.SUPPRESS)
    parser.add_argument("--timing-log", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        serve(int(args.serve[0]), float(args.serve[1]), args.timing_log)
        return

    from policy.smolvla.backend import tiny_checkpoint

    pretrained = tiny_checkpoint()
    runs: list[Run] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="async_lerobot_") as tmp:
        workdir = Path(tmp)
        os.chdir(workdir)  # lerobot's client logger writes logs/ into the cwd
        logging.getLogger("robot_client").setLevel(logging.WARNING)
        for latency_s in args.latencies:
            with ServerProcess(latency_s, workdir) as server:
                warm_up(server, pretrained)
                for _ in range(args.repeats):
                    for run in (run_ours, run_lerobot):
                        r = run(server, pretrained, args.seconds)
                        runs.append(r)
                        print(
                            f"L={latency_s:g} s {r.client:>7}: {r.actions_per_s:.2f} actions/s, "
                            f"{r.idle_ticks} idle of {r.ticks} ticks, {r.chunks} chunks, "
                            f"{r.observations_sent} observations, latency "
                            f"{r.chunk_latency_s:.3f} s",
                            flush=True,
                        )
                        time.sleep(latency_s + 1.0)  # let the last chunk in flight finish
    print(f"\nH = {H}, {FPS} fps, g = {G}, {AGGREGATE}, {args.seconds:g} s per run")
    print(_table(runs))
    meta = {
        "chunk_size": H,
        "fps": FPS,
        "threshold": G,
        "aggregate": AGGREGATE,
        "seconds": args.seconds,
        "repeats": args.repeats,
        "policy": "tiny random SmolVLA (policy.smolvla.backend.tiny_checkpoint)",
        "cameras": list(CAMERAS),
        "cpu_count": os.cpu_count(),
        "load_avg_1min_at_end": os.getloadavg()[0],
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"meta": meta, "runs": [asdict(r) for r in runs]}, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
