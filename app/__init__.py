"""The playground application: wires scenes and policies to the CLI and the Viser UI.

`app` is the only package that imports viser. Importing it selects EGL for MuJoCo's offscreen
rendering (unless `MUJOCO_GL` is set), before anything imports mujoco.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
