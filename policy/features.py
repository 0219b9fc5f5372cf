"""LeRobot feature names and shapes, in one place: the recorder, the policy side and training
all import them from here.

Units: `observation.state` and `action` are SO-100 units (5 x [deg], gripper [0..100]); images
are uint8 (H, W, 3) RGB videos; fps is the control rate [Hz].
"""

from __future__ import annotations

from typing import Any, Final

from scenes.so100 import FEATURE_NAMES, ROBOT_TYPE
from scenes.tabletop import CAMERAS, CONTROL_HZ

FPS: Final = CONTROL_HZ
STATE: Final = "observation.state"
ACTION: Final = "action"
IMAGE_PREFIX: Final = "observation.images."
IMAGE_SIZE: Final = 256  # [px] recorded camera frames are IMAGE_SIZE x IMAGE_SIZE
TASK: Final = "task"

__all__ = [
    "ACTION",
    "CAMERAS",
    "FEATURE_NAMES",
    "FPS",
    "IMAGE_PREFIX",
    "IMAGE_SIZE",
    "ROBOT_TYPE",
    "STATE",
    "TASK",
    "dataset_features",
    "image_key",
]


def image_key(camera: str) -> str:
    """`top` -> `observation.images.top`."""
    return IMAGE_PREFIX + camera


def dataset_features(
    cameras: tuple[str, ...] = CAMERAS, image_size: int = IMAGE_SIZE
) -> dict[str, dict[str, Any]]:
    """The `features` argument of `LeRobotDataset.create` for this scene."""
    feats: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": (6,), "names": list(FEATURE_NAMES)},
        ACTION: {"dtype": "float32", "shape": (6,), "names": list(FEATURE_NAMES)},
    }
    for cam in cameras:
        feats[image_key(cam)] = {
            "dtype": "video",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    return feats
