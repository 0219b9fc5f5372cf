"""The simulated world: MuJoCo models of the SO-100 tabletop, tasks, IK. No viser, no torch.

Importing this package selects EGL for MuJoCo's offscreen rendering unless `MUJOCO_GL` is set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

EGL_HINT = (
    "MuJoCo could not create an offscreen OpenGL context (MUJOCO_GL={gl}). On Linux install "
    "EGL/Mesa (Debian: apt-get install libegl1 libgl1 libgles2) and set MUJOCO_GL=egl."
)
