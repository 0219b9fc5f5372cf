"""Episode videos: render recorded `qpos` frames offscreen and encode them as H.264 MP4 (PyAV).

Rendering happens after the rollout, from the `qpos` of each recorded tick, so recording costs
the rollout only a copy per tick. Images are uint8 (H, W, 3) RGB; `fps` is frames per second
of the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np


def write_mp4(
    path: Path,
    model: mujoco.MjModel,
    qpos_frames: Sequence[np.ndarray],
    camera: str = "top",
    fps: int = 30,
    size: int = 256,
) -> int:
    """Render `camera` at each `qpos` (nq,) of `qpos_frames` and write an MP4 of `size` x
    `size` px at `fps` [1/s] to `path`. Returns the number of frames written. Raises
    `scenes.render.RenderUnavailableError` when offscreen rendering is impossible."""
    import av

    from scenes.render import CameraRenderer

    renderer = CameraRenderer(model, size, size)
    try:
        with av.open(str(path), mode="w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height = size, size
            stream.pix_fmt = "yuv420p"
            for qpos in qpos_frames:
                image = renderer.render(qpos, (camera,))[camera]  # (size, size, 3) uint8
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                container.mux(stream.encode(frame))
            container.mux(stream.encode())  # flush
    finally:
        renderer.close()
    return len(qpos_frames)


__all__ = ["write_mp4"]
