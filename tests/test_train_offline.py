"""lerobot-train finetunes the tiny offline SmolVLA on a DatasetWriter dataset, no hub."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.smolvla import SmolVLAPolicy

from policy.data.writer import DatasetWriter
from policy.features import IMAGE_SIZE
from policy.smolvla.offline import (
    SIZES,
    build_random_pretrained,
    build_smolvlm_dir,
    make_random_policy,
    make_smolvla_config,
    predict_chunk,
)
from policy.train.args import base_args

LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")


def synthetic_images(t: int) -> dict[str, np.ndarray]:
    """Two distinct, moving uint8 pictures (a gradient shifted by `t`)."""
    ramp = (np.arange(IMAGE_SIZE, dtype=np.int64)[None, :] + 4 * t) % 256
    top = np.repeat(ramp[:, :, None].repeat(IMAGE_SIZE, 0), 3, axis=2).astype(np.uint8)
    return {"top": top, "wrist": top[::-1].copy()}


def write_dataset(data_dir: Path, name: str, episodes: int = 2, ticks: int = 10) -> Path:
    writer = DatasetWriter(data_dir, name)
    for ep in range(episodes):
        frames = []
        for t in range(ticks):
            state = np.array([t, -t, 2 * t, 0, 5, 50 + ep], np.float32)  # SO-100 units
            frames.append((state, state + 1.0, synthetic_images(t)))
        writer.write_episode(frames, f"move the arm {ep}")
    return writer.root


@pytest.fixture(scope="module")
def vlm_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_smolvlm_dir("tiny", tmp_path_factory.mktemp("cache"))


def test_tiny_policy_predicts_a_chunk(vlm_dir: Path, tmp_path: Path) -> None:
    config = make_smolvla_config(vlm_dir, "tiny")
    out = build_random_pretrained(tmp_path / "pm", "tiny", cache_dir=vlm_dir.parent)
    policy = SmolVLAPolicy.from_pretrained(out)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(out))
    chunk = predict_chunk(policy, pre, post, np.zeros(6), synthetic_images(0), "pick the cube")
    assert chunk.shape == (config.chunk_size, 6) and np.all(np.isfinite(chunk))
    # the same weights give the same chunk from the in-memory policy (same noise seed)
    fresh, fpre, fpost = make_random_policy(config)
    torch.manual_seed(1)
    a = predict_chunk(fresh, fpre, fpost, np.zeros(6), synthetic_images(0), "pick the cube")
    torch.manual_seed(1)
    b = predict_chunk(policy, pre, post, np.zeros(6), synthetic_images(0), "pick the cube")
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-3)


def test_unknown_size_lists_the_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\['full', 'small', 'small-256', 'tiny'\]"):
        build_smolvlm_dir("huge", tmp_path)
    assert SIZES["full"].image_seq_len == 64 and SIZES["tiny"].image_seq_len == 4
    # SmolVLA's 64 visual tokens a camera
    assert SIZES["small"].image_seq_len == SIZES["small-256"].image_seq_len == 64


def test_small_from_scratch_trains_its_whole_backbone(tmp_path: Path) -> None:
    """A random backbone left frozen (lerobot's default) never learns to see: the `small`
    recipe unfreezes it, at 128 px; `tiny` keeps the measured default."""
    small = base_args("small", "cpu", tmp_path)
    assert "--policy.freeze_vision_encoder=false" in small
    assert "--policy.train_expert_only=false" in small
    assert "--policy.resize_imgs_with_padding=[128,128]" in small
    vlm = next(a.split("=", 1)[1] for a in small if a.startswith("--policy.vlm_model_name="))
    assert Path(vlm).name.startswith("smolvlm-small-")
    assert "--policy.train_expert_only=false" not in base_args("tiny", "cpu", tmp_path)


@pytest.mark.slow
def test_lerobot_train_two_steps_offline(vlm_dir: Path, tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "data", "train2")
    out = tmp_path / "run"
    cmd = [
        str(LEROBOT_TRAIN),
        "--policy.type=smolvla",
        f"--policy.vlm_model_name={vlm_dir}",
        "--policy.load_vlm_weights=false",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--policy.num_vlm_layers=4",
        "--policy.num_steps=4",
        "--policy.resize_imgs_with_padding=[64,64]",
        "--dataset.repo_id=local/train2",
        f"--dataset.root={root}",
        "--dataset.video_backend=pyav",
        f"--output_dir={out}",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        "--wandb.enable=false",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = SmolVLAPolicy.from_pretrained(ckpt)
    assert policy.config.vlm_model_name == str(vlm_dir)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    chunk = predict_chunk(policy, pre, post, np.zeros(6), synthetic_images(3), "move the arm 0")
    assert chunk.shape == (policy.config.chunk_size, 6) and np.all(np.isfinite(chunk))
    # the checkpoint's normalizer carries this dataset's stats
    meta = LeRobotDatasetMetadata("local/train2", root=root)
    norm = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    np.testing.assert_allclose(
        np.asarray(norm.stats["observation.state"]["mean"]),
        meta.stats["observation.state"]["mean"],
        rtol=1e-5,
    )
