"""Finding and vetting a lerobot SmolVLA checkpoint before its weights are loaded.

A checkpoint is lerobot's `pretrained_model` layout (`config.json`, `model.safetensors`,
`policy_preprocessor.json`, `policy_postprocessor.json` + their `.safetensors` state). A user may
name the training run dir `OUT`, `OUT/checkpoints/last/pretrained_model`, or the
`pretrained_model` dir itself; `resolve_checkpoint` accepts all three. A run the few-shot recipe
blended with its base (`OUT/blended/pretrained_model`, `policy.smolvla.blend`) resolves to that
blend: the run's policy; its `checkpoints/` stay lerobot-train's own.

`read_async_settings` reads the asynchronous-inference settings a checkpoint recommends for
itself (its `card.json`'s `async` block: threshold g, aggregate function), the settings it was
measured at; `read_noise_scale` its `sampling` block: the scale of the flow-matching noise its
chunks start from (1 = lerobot's sampling, 0 = every chunk from the noise's mean).

`check_features` compares the checkpoint's declared features with this scene (state [6] and
action [6] in SO-100 units, cameras `top` / `wrist`) and returns which checkpoint image key each
scene camera feeds: our own checkpoints use `observation.images.top/wrist`, `smolvla_base`-style
ones `observation.images.camera1` (top) / `camera2` (wrist).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Final

from policy.features import ACTION, CAMERAS, IMAGE_PREFIX, STATE, image_key
from policy.runtime.controller import AsyncConfig

#: Where a finetune run keeps its blend with its base (`policy.smolvla.blend`), the run's policy.
BLENDED: Final = Path("blended", "pretrained_model")
#: Files a `pretrained_model` dir must hold.
REQUIRED_FILES: Final = ("config.json", "model.safetensors")
#: smolvla_base's camera names for the scene cameras (camera3 = side, unused here).
BASE_CAMERA_ALIASES: Final = {"top": "camera1", "wrist": "camera2"}
HUB_ID: Final = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


class CheckpointError(ValueError):
    """A checkpoint directory that is missing, incomplete or unreadable."""


class CheckpointMismatch(ValueError):
    """A well-formed checkpoint whose features or normalization stats do not fit this scene."""


def is_hub_id(spec: str) -> bool:
    """`owner/name` that is not an existing or explicit local path."""
    return (
        HUB_ID.fullmatch(spec) is not None
        and not spec.startswith((".", "/", "~"))
        and not Path(spec).expanduser().exists()
    )


def resolve_checkpoint(path: str | Path) -> Path:
    """The `pretrained_model` dir for a run dir, a `.../pretrained_model` dir or a checkpoint
    step dir; `CheckpointError` names what is missing."""
    p = Path(path).expanduser()
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist")
    if not p.is_dir():
        raise CheckpointError(f"checkpoint {p} is a file; give its directory")
    candidates = (
        p,
        p / "pretrained_model",
        p / BLENDED,  # a run the few-shot recipe blended: its policy, before lerobot's last
        p / "checkpoints" / "last" / "pretrained_model",
    )
    for c in candidates:
        if (c / "config.json").is_file():
            break
    else:
        step_dirs = sorted((p / "checkpoints").glob("*/pretrained_model"))
        hint = f"; found {[str(s) for s in step_dirs]}" if step_dirs else ""
        raise CheckpointError(
            f"{p} is not a lerobot checkpoint: no config.json in it, in pretrained_model/ or in "
            f"checkpoints/last/pretrained_model/{hint}"
        )
    missing = [f for f in REQUIRED_FILES if not (c / f).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint {c} is incomplete: missing {', '.join(missing)}")
    return c


def read_config(ckpt: Path) -> dict[str, Any]:
    """`config.json` of a `pretrained_model` dir as a dict; `CheckpointError` if it is bad."""
    f = ckpt / "config.json"
    try:
        cfg = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{f} is not valid JSON: {e}") from e
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{f} holds a {type(cfg).__name__}, not a JSON object")
    if cfg.get("type") != "smolvla":
        raise CheckpointMismatch(
            f"{ckpt} is a {cfg.get('type')!r} policy; this backend loads 'smolvla' checkpoints"
        )
    for key in ("input_features", "output_features"):
        if not isinstance(cfg.get(key), dict):
            raise CheckpointError(f"{f} lacks a '{key}' object")
    return cfg


#: The file beside `config.json` that describes a checkpoint (what it is, what it scored).
CARD: Final = "card.json"


def read_card(ckpt: Path) -> dict[str, Any]:
    """`ckpt/card.json` as a dict: {} where there is none or it holds no JSON object;
    `CheckpointError` where it is unreadable."""
    f = ckpt / CARD
    if not f.is_file():
        return {}
    try:
        card = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{f} is not valid JSON: {e}") from e
    return card if isinstance(card, dict) else {}


def read_async_settings(ckpt: Path) -> AsyncConfig | None:
    """The async settings `ckpt/card.json` recommends (`{"async": {"threshold": g,
    "aggregate": name}}`), or None where there is no card or it names none. A card that is
    unreadable or names a bad g or an unknown aggregate raises `CheckpointError`: a
    checkpoint that would silently run at other settings than it says is malformed."""
    f = ckpt / CARD
    block = read_card(ckpt).get("async")
    if block is None:
        return None
    if not isinstance(block, dict) or set(block) - {"threshold", "aggregate", "why"}:
        raise CheckpointError(
            f"{f}: 'async' must be an object with 'threshold' and/or 'aggregate' (and 'why')"
        )
    g = block.get("threshold", AsyncConfig.threshold)
    if isinstance(g, bool) or not isinstance(g, int | float):
        raise CheckpointError(f"{f}: async threshold must be a number in [0, 1], got {g!r}")
    try:
        return AsyncConfig(float(g), str(block.get("aggregate", AsyncConfig.aggregate)))
    except ValueError as e:  # g out of range (NaN too), or an unknown aggregate
        raise CheckpointError(f"{f}: {e}") from None


#: Noise scales a card may name: 0 (deterministic chunks) .. 1 (lerobot's sampling).
NOISE_SCALE_RANGE: Final = (0.0, 1.0)


def check_noise_scale(scale: object, where: str) -> float:
    """`scale` as a float in `NOISE_SCALE_RANGE`, else `ValueError` naming `where`."""
    lo, hi = NOISE_SCALE_RANGE
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not lo <= scale <= hi:
        raise ValueError(f"{where}: the noise scale must be a number in [{lo:g}, {hi:g}], "
                         f"got {scale!r}")  # fmt: skip
    return float(scale)


def read_noise_scale(ckpt: Path) -> float | None:
    """The flow-matching noise scale `ckpt/card.json` recommends (`{"sampling":
    {"noise_scale": s}}`), or None where there is no card or it names none. A bad block
    raises `CheckpointError`, as in `read_async_settings`."""
    f = ckpt / CARD
    block = read_card(ckpt).get("sampling")
    if block is None:
        return None
    if (
        not isinstance(block, dict)
        or "noise_scale" not in block
        or set(block) - {"noise_scale", "why"}
    ):
        raise CheckpointError(f"{f}: 'sampling' must be an object with 'noise_scale' (and 'why')")
    try:
        return check_noise_scale(block["noise_scale"], str(f))
    except ValueError as e:
        raise CheckpointError(str(e)) from None


def write_async_card(
    ckpt: Path, settings: AsyncConfig | None, what: str, noise_scale: float | None = None
) -> Path:
    """Give `ckpt` a `card.json` recommending `settings` (its `async` block) and `noise_scale`
    (its `sampling` block), each where given, keeping a card it has with those blocks
    replaced; `what` says where the checkpoint came from. Returns the file."""
    f = ckpt / CARD
    card = read_card(ckpt) or {"what": what}
    if settings is not None:
        card["async"] = {"threshold": settings.threshold, "aggregate": settings.aggregate}
    if noise_scale is not None:
        card["sampling"] = {"noise_scale": check_noise_scale(noise_scale, str(f))}
    tmp = f.with_name(f.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n")
    tmp.replace(f)
    return f


def _shape(feature: Any, key: str) -> tuple[int, ...]:
    try:
        return tuple(int(d) for d in feature["shape"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"feature {key!r} has no readable shape: {feature!r}") from e


def check_features(cfg: dict[str, Any], scene_cameras: tuple[str, ...] = CAMERAS) -> dict[str, str]:
    """Scene camera -> checkpoint image key, after checking state [6] and action [6].

    Raises `CheckpointMismatch` naming the feature that does not fit.
    """
    inputs: dict[str, Any] = cfg["input_features"]
    outputs: dict[str, Any] = cfg["output_features"]
    if STATE not in inputs:
        raise CheckpointMismatch(
            f"checkpoint has no '{STATE}' input (it has {sorted(inputs)}); the scene gives the "
            "6 SO-100 joints"
        )
    if (s := _shape(inputs[STATE], STATE)) != (6,):
        raise CheckpointMismatch(
            f"checkpoint state dim is {s}, the SO-100 scene has (6,) (5 joints [deg] + gripper)"
        )
    if ACTION not in outputs:
        raise CheckpointMismatch(f"checkpoint has no '{ACTION}' output (it has {sorted(outputs)})")
    if (a := _shape(outputs[ACTION], ACTION)) != (6,):
        raise CheckpointMismatch(
            f"checkpoint action dim is {a}, the SO-100 scene takes (6,) joint targets"
        )
    images = [k for k, v in inputs.items() if isinstance(v, dict) and v.get("type") == "VISUAL"]
    mapping: dict[str, str] = {}
    for cam in scene_cameras:
        for key in (image_key(cam), IMAGE_PREFIX + BASE_CAMERA_ALIASES.get(cam, cam)):
            if key in images:
                mapping[cam] = key
                break
    if not mapping:
        raise CheckpointMismatch(
            f"no scene camera ({', '.join(scene_cameras)}) maps to the checkpoint's image inputs "
            f"{images}; expected {[image_key(c) for c in scene_cameras]} or "
            f"{[IMAGE_PREFIX + BASE_CAMERA_ALIASES[c] for c in BASE_CAMERA_ALIASES]}"
        )
    return mapping


def check_stats(stats: dict[str, dict[str, Any]] | None, where: str) -> None:
    """Normalization stats must cover `observation.state` and `action` with (6,) mean/std.

    Stats keyed for other features (lerobot#1763) would make lerobot skip normalization
    silently; this makes that loud. Raises `CheckpointMismatch`.
    """
    stats = stats or {}
    for key in (STATE, ACTION):
        if key not in stats:
            raise CheckpointMismatch(
                f"{where} has no normalization stats for '{key}' (stats are keyed "
                f"{sorted(stats) or 'for nothing'}); finetune on your own dataset so its stats "
                "are stored with the checkpoint"
            )
        for stat in ("mean", "std"):
            value = stats[key].get(stat)
            if value is None:
                raise CheckpointMismatch(f"{where}: stats for '{key}' lack '{stat}'")
            if tuple(value.shape) != (6,):
                raise CheckpointMismatch(
                    f"{where}: '{key}' {stat} has shape {tuple(value.shape)}, expected (6,)"
                )


__all__ = [
    "BLENDED",
    "BASE_CAMERA_ALIASES",
    "CARD",
    "CheckpointError",
    "CheckpointMismatch",
    "check_features",
    "check_stats",
    "is_hub_id",
    "NOISE_SCALE_RANGE",
    "check_noise_scale",
    "read_async_settings",
    "read_card",
    "read_noise_scale",
    "read_config",
    "resolve_checkpoint",
    "write_async_card",
]
