"""Domain randomisation for generated demonstrations: scene options drawn from a seed.

Within limits that keep every task solvable and judged the same way: cube colours stay
recognisably red / green / blue (small hue and brightness changes), cube edges 2.35-2.65 cm,
lighting intensity 0.35-0.75, top camera moved up to 1.5 cm, table colour from light to dark wood.
"""

from __future__ import annotations

import colorsys

import numpy as np

from scenes.tabletop import CUBE_COLORS, CUBE_HALF, CUBE_RGBA, SceneOptions

CUBE_HALF_RANGE = (CUBE_HALF * 0.94, CUBE_HALF * 1.06)  # [m]
CAMERA_JITTER = 0.015  # [m] per axis
LIGHT_RANGE = (0.35, 0.75)


def _jitter_rgb(rgba: tuple[float, ...], rng: np.random.Generator) -> tuple[float, ...]:
    h, s, v = colorsys.rgb_to_hsv(*rgba[:3])
    h = (h + rng.uniform(-0.03, 0.03)) % 1.0
    s = float(np.clip(s * rng.uniform(0.8, 1.1), 0.4, 1.0))
    v = float(np.clip(v * rng.uniform(0.75, 1.15), 0.35, 1.0))
    return (*colorsys.hsv_to_rgb(h, s, v), 1.0)


def random_options(rng: np.random.Generator, base: SceneOptions = SceneOptions()) -> SceneOptions:
    """A randomised copy of `base` (same layout, same object names)."""
    wood = rng.uniform(0.0, 1.0)  # 0 light .. 1 dark
    table = (0.72 - 0.4 * wood, 0.58 - 0.32 * wood, 0.42 - 0.25 * wood, 1.0)
    cam = np.asarray(base.top_camera_pos) + rng.uniform(-CAMERA_JITTER, CAMERA_JITTER, 3)
    return SceneOptions(
        table_rgba=tuple(float(c) for c in table),  # type: ignore[arg-type]
        cube_rgba=tuple(_jitter_rgb(CUBE_RGBA[c], rng) for c in CUBE_COLORS),  # type: ignore[arg-type]
        cube_half=float(rng.uniform(*CUBE_HALF_RANGE)),
        light_diffuse=float(rng.uniform(*LIGHT_RANGE)),
        top_camera_pos=tuple(float(v) for v in cam),  # type: ignore[arg-type]
        offscreen_size=base.offscreen_size,
    )
