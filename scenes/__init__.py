"""The simulated world: MuJoCo models of the SO-100 tabletop, tasks, IK. No viser, no torch.

Importing this package selects EGL for MuJoCo's offscreen rendering unless `MUJOCO_GL` is set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
