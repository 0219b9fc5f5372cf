"""`SimSO100`, our tabletop as a lerobot `Robot`: lerobot's factory builds it, it speaks SO-100
units under lerobot's feature names, and the physics follows its clock."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lerobot.robots import make_robot_from_config
from lerobot.utils.feature_utils import hw_to_dataset_features

from policy.bridge.simso100 import SimSO100, SimSO100Config
from scenes.so100 import FEATURE_NAMES


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0  # [s]

    def __call__(self) -> float:
        return self.t


def _robot(tmp_path: Path, cameras: tuple[str, ...] = ()) -> tuple[SimSO100, FakeClock]:
    config = SimSO100Config(cameras=cameras, image_size=32, calibration_dir=tmp_path)
    robot = make_robot_from_config(config)  # lerobot's factory finds simso100.SimSO100
    assert isinstance(robot, SimSO100)
    clock = FakeClock()
    robot.clock = clock
    robot.connect()
    return robot, clock


def _state(obs: dict) -> np.ndarray:
    return np.array([obs[name] for name in FEATURE_NAMES])  # (6,) SO-100 units


def test_features_are_lerobots_so100_names(tmp_path: Path) -> None:
    robot, _ = _robot(tmp_path, cameras=("top",))
    features = hw_to_dataset_features(robot.observation_features, "observation", use_video=False)
    assert features["observation.state"]["names"] == list(FEATURE_NAMES)
    assert features["observation.images.top"]["shape"] == (32, 32, 3)
    assert list(robot.action_features) == list(FEATURE_NAMES)  # the client indexes by order
    image = robot.get_observation()["top"]
    assert image.dtype == np.uint8 and image.shape == (32, 32, 3) and image.std() > 0


def test_action_round_trips_and_the_arm_reaches_it(tmp_path: Path) -> None:
    robot, clock = _robot(tmp_path)
    target = np.array([10.0, -20.0, 15.0, 5.0, -30.0, 40.0])  # 5 x [deg], gripper [0..100]
    sent = robot.send_action(dict(zip(FEATURE_NAMES, target, strict=True)))
    np.testing.assert_allclose(_state(sent), target, atol=1e-9)  # in range: sent as asked
    for _ in range(3):  # 3 s, in 1 s steps (the catch-up limit)
        clock.t += 1.0
        obs = robot.get_observation()
    assert robot.env is not None and robot.env.tick == 90  # 30 ticks per second of clock
    np.testing.assert_allclose(_state(obs), target, atol=1.0)  # held there [deg]


def test_out_of_range_action_is_clipped_and_reported(tmp_path: Path) -> None:
    robot, _ = _robot(tmp_path)
    sent = robot.send_action(dict(zip(FEATURE_NAMES, [0, 0, 0, 0, 0, 150.0], strict=True)))
    assert sent["gripper.pos"] == pytest.approx(100.0)
    with pytest.raises(KeyError, match="gripper.pos"):
        robot.send_action({"shoulder_pan.pos": 0.0})


def test_unknown_camera_names_the_scene_cameras() -> None:
    with pytest.raises(ValueError, match="top"):
        SimSO100Config(cameras=("front",))
