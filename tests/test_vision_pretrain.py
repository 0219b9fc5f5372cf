"""Vision pretraining: cube centres projected into the cameras land on the cubes' pixels, the
angle labels are the angle of the cube's outline in the image, the labels name the token
SmolVLA sees them in, and `pretrain` writes a `small` SmolVLA base
that carries the pretrained encoder (frozen), loads offline and predicts actions."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from safetensors.torch import load_file

from app.cli.main import main
from policy.train.pretrain.vision import (
    CubeViews,
    angle_targets,
    quarter_turn_error,
    targets,
)
from scenes.camera import image_angle, project
from scenes.env import TabletopEnv
from scenes.render import CameraRenderer
from scenes.tabletop import CAMERAS, CUBE_COLORS
from tests.support.first_chunk import first_chunk

#: Cube centres [m] clear of the arm in its home pose, seen by both cameras.
CLEAR = {"red": (0.26, -0.07), "green": (0.27, 0.0), "blue": (0.25, 0.07)}


def test_a_projected_cube_centre_is_that_cubes_colour_in_both_cameras() -> None:
    env = TabletopEnv()
    env.reset(0, cube_xy={c: np.array(xy) for c, xy in CLEAR.items()})
    renderer = CameraRenderer(env.model)
    try:
        frames = renderer.render(env.data.qpos.copy(), CAMERAS)
        centres = np.array([env.cube_pos(c) for c in CUBE_COLORS])
        for cam in CAMERAS:
            uv, inside = project(renderer.model, renderer.data, cam, centres, 256, 256)
            assert inside.all(), f"{cam}: a cube out of view at {uv}"
            for k, (u, v) in enumerate(uv.round().astype(int)):
                rgb = frames[cam][v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).mean(0)
                assert int(np.argmax(rgb)) == k, f"{cam}: {CUBE_COLORS[k]} centre shows {rgb}"
        behind = np.array([[0.21, 0.0, 1.5]])  # above the top camera
        assert not project(renderer.model, renderer.data, "top", behind, 256, 256)[1][0]
    finally:
        renderer.close()


def _outline_angle(image: np.ndarray, u: float, v: float) -> float:
    """The angle [deg, mod 90] of the minimum-area rectangle around the red blob at (u, v)."""
    rgb = image.astype(int)
    red = (rgb[..., 0] - np.maximum(rgb[..., 1], rgb[..., 2]) > 60).astype(np.uint8)
    _, blobs = cv2.connectedComponents(red)
    blob = (blobs == blobs[round(v), round(u)]).astype(np.uint8)
    contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return cv2.minAreaRect(max(contours, key=cv2.contourArea))[2] % 90


@pytest.mark.parametrize("yaw", [0.0, 0.3, -0.6, 0.7])
def test_the_angle_label_is_the_angle_of_the_cube_outline_in_both_cameras(yaw: float) -> None:
    env = TabletopEnv()
    env.reset(0, cube_xy={c: np.array(xy) for c, xy in CLEAR.items()})
    red = np.array([*CLEAR["red"], env.options.cube_half])
    env.set_cube_pose("red", red, yaw)
    renderer = CameraRenderer(env.model)
    try:
        frames = renderer.render(env.data.qpos.copy(), CAMERAS)
        body = env.model.body("cube_red").id
        centre = renderer.data.xpos[[body]]
        edge = renderer.data.xmat[body].reshape(3, 3)[None, :, 0]
        for cam in CAMERAS:
            label = image_angle(renderer.model, renderer.data, cam, centre, edge, 256, 256)[0]
            uv, _ = project(renderer.model, renderer.data, cam, centre, 256, 256)
            seen = np.deg2rad(_outline_angle(frames[cam], *uv[0]))
            off = np.rad2deg(quarter_turn_error(np.array(label), np.array(seen)))
            # the wrist camera looks at the cube obliquely: its side faces widen the outline
            assert off < (3.0 if cam == "top" else 8.0), f"{cam}: label off the outline {off}"
    finally:
        renderer.close()


def test_angle_targets_are_quarter_turn_symmetric_and_masked() -> None:
    images = np.zeros((1, 256, 256, 3), np.uint8)
    uv = np.zeros((1, 3, 2), np.float32)
    visible = np.array([[True, True, False]])
    angle = np.array([[0.2, 0.2 + np.pi / 2, 0.2]], np.float32)
    target, known = angle_targets(CubeViews(images, uv, visible, angle))
    assert np.allclose(target[0, 0].numpy(), target[0, 1].numpy(), atol=1e-5)  # a quarter turn
    assert known[0].tolist() == [True, True, False]  # out of view: no label
    no_angles = angle_targets(CubeViews(images, uv, visible))[1]
    assert not no_angles.any()
    assert np.isclose(quarter_turn_error(np.array(0.05), np.array(np.pi / 2 - 0.05)), 0.1)


def test_labels_name_the_token_cell_or_none() -> None:
    images = np.zeros((2, 256, 256, 3), np.uint8)
    uv = np.array([[[0.0, 0.0], [255.0, 17.0], [40.0, 200.0]]] * 2, np.float32)
    visible = np.array([[True, True, True], [True, False, True]])
    cell, where = targets(CubeViews(images, uv, visible), grid=8)
    assert cell[0].tolist() == [0, 7, 6 * 8 + 1]  # 32 px cells: (row 0, col 7), (row 6, col 1)
    assert cell[1, 1] == 64  # not visible: the "none" class
    assert np.allclose(where[0, 2].numpy(), [40 / 256, 200 / 256])  # in the whole image


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pv") / "pv"
    args = [
        "pretrain",
        "--out",
        str(out),
        "--episodes",
        "10",
        "--steps",
        "20",
        "--ground-steps",
        "20",
    ]
    assert main([*args, "--workers", "2"]) == 0
    return out


def test_pretrain_writes_a_base_with_its_encoder_frozen_and_its_language_grounded(
    pretrained: Path,
) -> None:
    summary = json.loads((pretrained / "pretrain.json").read_text())
    assert summary["views"] > 300 and summary["held_out_views"] > 20
    assert 0.0 <= summary["cell_accuracy"] <= 1.0
    assert 0.0 <= summary["median_angle_error_deg"] <= 45.0  # the renders carry angles
    with np.load(pretrained / "views.npz") as views:
        assert "angle" in views.files and np.isfinite(views["angle"]).mean() > 0.9
    base = pretrained / "pretrained_model"
    config = json.loads((base / "config.json").read_text())
    assert config["freeze_vision_encoder"] is True and config["train_expert_only"] is True
    weights = load_file(str(base / "model.safetensors"))
    vision = [k for k in weights if ".vision_model." in k]
    assert vision, "no vision encoder in the base"
    # the encoder is the pretrained one, not the random initialisation of a fresh `small`
    from policy.smolvla.offline import build_random_pretrained

    fresh = load_file(
        str(build_random_pretrained(pretrained / "fresh", "small") / "model.safetensors")
    )
    assert any(not np.allclose(weights[k].numpy(), fresh[k].numpy()) for k in vision)
    # the same random start (the action expert, which pretraining never touches, is equal) ...
    expert = [k for k in weights if ".lm_expert." in k]
    assert expert and all(np.array_equal(weights[k].numpy(), fresh[k].numpy()) for k in expert)
    # ... but the VLM layers were trained by the language grounding
    text = [k for k in weights if ".text_model.layers." in k]
    assert any(not np.allclose(weights[k].numpy(), fresh[k].numpy()) for k in text)
    for key in ("ground_median_error_px", "ground_within_cube", "ground_closest_is_named"):
        assert key in summary
    assert 0.0 <= summary["ground_closest_is_named"] <= 1.0


def test_the_base_loads_offline_and_predicts_a_chunk_in_joint_units(pretrained: Path) -> None:
    from policy.smolvla.backend import load_policy_spec

    env = TabletopEnv()
    env.reset(1)
    policy = load_policy_spec(str(pretrained / "pretrained_model"), env.model, fast=None)
    assert first_chunk(policy, env, "put the red cube in the bin").shape == (50, 6)


def test_a_small_256_base_sees_the_renders_at_full_size_and_loads(
    pretrained: Path, tmp_path: Path
) -> None:
    """`--size small-256`: the same 64 tokens from 256 px images in 16 px patches; scored per
    camera; its base names its own SmolVLM and predicts in joint units."""
    import shutil

    from policy.smolvla.backend import load_policy_spec

    out = tmp_path / "p256"
    out.mkdir()
    shutil.copy(pretrained / "views.npz", out / "views.npz")  # the same renders, not redone
    args = ["pretrain", "--out", str(out), "--steps", "5", "--ground-steps", "0", "--workers", "1"]
    assert main([*args, "--size", "small-256"]) == 0
    summary = json.loads((out / "pretrain.json").read_text())
    assert summary["size"] == "small-256"
    for cam in ("top", "wrist"):
        assert 0.0 <= summary[f"{cam}_median_angle_error_deg"] <= 45.0
    config = json.loads((out / "pretrained_model" / "config.json").read_text())
    assert config["resize_imgs_with_padding"] == [256, 256]
    assert Path(config["vlm_model_name"]).name.startswith("smolvlm-small-256-")
    env = TabletopEnv()
    env.reset(2)
    policy = load_policy_spec(str(out / "pretrained_model"), env.model, fast=None)
    assert first_chunk(policy, env, "put the red cube in the bin").shape == (50, 6)
