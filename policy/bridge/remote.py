"""A policy served by lerobot's own async policy server (gRPC), behind our `Policy` interface.

For users who outgrow one machine: `python -m lerobot.async_inference.policy_server` runs on a
GPU box, this client sends it observations and gets action chunks back. Our `AsyncController`
keeps doing the scheduling and merging; every request is sent with `must_go=True`, so lerobot's
similarity filter (which can collapse async into sync, lerobot#1557) never drops one.

Joint state travels in SO-100 units (degrees, gripper 0..100) under lerobot's motor names, as
the server's filter and SO-100 checkpoints expect; images as uint8 (H, W, 3).

Security: every payload of lerobot's protocol is a Python pickle on an insecure channel, so a
peer can run code in this process. Only loopback addresses are accepted unless the caller says
the peer is trusted.
"""

from __future__ import annotations

import pickle  # nosec: lerobot's wire format; peers are loopback or explicitly trusted
import time

import grpc
import numpy as np
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import grpc_channel_options, send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features

from policy.features import IMAGE_SIZE
from policy.net import is_loopback
from policy.types import ActionChunk, Observation
from scenes.so100 import FEATURE_NAMES, so100_limits


class UntrustedPeerError(ValueError):
    """A non-loopback policy server without the explicit trust flag."""


def parse_address(address: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port), with a clear error for anything else."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"a policy server address is HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


class LeRobotRemotePolicy:
    """`Policy` whose `infer` is one round trip to a lerobot `PolicyServer`."""

    needs_cubes = False

    def __init__(
        self,
        address: str,
        pretrained: str,
        *,
        policy_type: str = "smolvla",
        chunk_size: int = 50,
        cameras: tuple[str, ...] = ("top", "wrist"),
        camera_names: dict[str, str] | None = None,
        device: str = "cpu",
        trusted: bool = False,
        timeout_s: float = 120.0,
    ) -> None:
        host, port = parse_address(address)
        if not trusted and not is_loopback(host):
            raise UntrustedPeerError(
                f"{address} is not a loopback address. lerobot's policy server exchanges "
                "pickles, which can run code in this process: pass --trust-policy-server only "
                "for a machine you control."
            )
        self.name = f"lerobot-remote:{pretrained}"
        self._limits = so100_limits()  # (6, 2) SO-100 units
        self.chunk_size = chunk_size
        self.cameras = cameras
        #: scene camera -> the camera name the checkpoint expects (e.g. top -> camera1)
        self.camera_names = camera_names or {c: c for c in cameras}
        self.timeout_s = timeout_s
        self._channel = grpc.insecure_channel(f"{host}:{port}", grpc_channel_options())
        self._stub = services_pb2_grpc.AsyncInferenceStub(self._channel)
        try:
            self._stub.Ready(services_pb2.Empty(), timeout=10.0)
        except grpc.RpcError as e:
            raise ConnectionError(f"no lerobot policy server answers at {address}: {e}") from e
        hw = {name: float for name in FEATURE_NAMES}
        hw |= {self.camera_names[c]: (IMAGE_SIZE, IMAGE_SIZE, 3) for c in cameras}
        features = hw_to_dataset_features(hw, "observation", use_video=False)
        setup = RemotePolicyConfig(policy_type, pretrained, features, chunk_size, device)
        try:
            self._stub.SendPolicyInstructions(
                services_pb2.PolicySetup(data=pickle.dumps(setup)), timeout=timeout_s
            )
        except grpc.RpcError as e:
            raise RuntimeError(f"the policy server could not load {pretrained!r}: {e}") from e

    def infer(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        raw: dict = {name: float(v) for name, v in zip(FEATURE_NAMES, obs.state, strict=True)}
        for cam in self.cameras:
            raw[self.camera_names[cam]] = obs.images[cam]
        raw["task"] = obs.task
        timed = TimedObservation(
            timestamp=time.time(), timestep=obs.timestep, observation=raw, must_go=True
        )
        chunks = send_bytes_in_chunks(pickle.dumps(timed), services_pb2.Observation, silent=True)
        self._stub.SendObservations(chunks, timeout=self.timeout_s)
        t_sent = time.perf_counter()
        reply = self._stub.GetActions(services_pb2.Empty(), timeout=self.timeout_s)
        if not reply.data:
            raise RuntimeError("the policy server returned no actions (it timed out waiting)")
        timed_actions = pickle.loads(reply.data)  # nosec: see module docstring
        actions = np.stack([np.asarray(a.get_action(), dtype=np.float64) for a in timed_actions])
        if actions.shape[1] < 6:
            raise ValueError(f"the served policy outputs {actions.shape[1]} values, not 6")
        lim = self._limits  # targets beyond the joint range are clipped, as the backend does
        return ActionChunk(
            start_timestep=obs.timestep,
            actions=np.clip(actions[:, :6], lim[:, 0], lim[:, 1]),
            instruction=obs.task,
            timings={"send_s": t_sent - t0, "total_s": time.perf_counter() - t0},
        )

    def reset(self) -> None:
        pass

    def close(self) -> None:
        self._channel.close()
