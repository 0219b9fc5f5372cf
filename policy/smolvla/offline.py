"""SmolVLA without the Hugging Face hub: a locally built SmolVLM directory and random weights.

`SmolVLAPolicy` always reads its VLM backbone's `config.json`, processor and tokenizer from
`config.vlm_model_name`; with `load_vlm_weights=False` it builds the VLM with random weights.
`build_smolvlm_dir` writes such a directory (a transformers `SmolVLMConfig` with a Llama text
model and a SmolVLM (SigLIP) vision model, a small byte-level BPE tokenizer with SmolVLM's
special tokens, a `SmolVLMProcessor`) in two sizes:

- `tiny`: for tests and CI (text 64 wide x 4 layers, vision 32 x 2 layers, 64 px images, 4
  visual tokens a camera);
- `small`: what a CPU can train to see the cubes (the same text model, vision 64 x 2 layers on
  128 px images in 8 px patches, pixel-shuffled 2x2 to SmolVLA's 64 visual tokens a camera);
- `full`: SmolVLM2-500M's shapes (text 960 x 32 layers, vision 768 x 12 layers, 512 px), for
  timing a real-sized policy with random weights.

The tokenizer is not SmolVLM2's: a real checkpoint (`lerobot/smolvla_base`) needs the real one.
Joint values are SO-100 units; images enter the preprocessor as float (3, H, W) in [0, 1].
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.smolvla import (
    SmolVLAConfig,
    SmolVLAPolicy,
    make_smolvla_pre_post_processors,
)
from lerobot.processor import PolicyProcessorPipeline
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    LlamaConfig,
    PreTrainedTokenizerFast,
    SmolVLMConfig,
    SmolVLMImageProcessor,
    SmolVLMProcessor,
    SmolVLMVideoProcessor,
)
from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

from policy.features import ACTION, CAMERAS, STATE, image_key
from scenes.so100 import so100_limits

DEFAULT_CACHE: Final = Path(
    os.environ.get("SMOLVLA_PLAYGROUND_CACHE", Path.home() / ".cache" / "smolvla-playground")
)
BUILD_VERSION: Final = 1  # bump when the built directory's contents change

#: SmolVLM's special tokens (what SmolVLA and `SmolVLMProcessor` look up).
SPECIAL_TOKENS: Final = {
    "pad_token": "<|endoftext|>",
    "bos_token": "<|im_start|>",
    "eos_token": "<end_of_utterance>",
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
_TOKENIZER_CORPUS: Final = (
    "pick up the red cube and place it on the green cube. push the blue cube to the left. "
    "stack the cubes. move the arm to the right. open the gripper, close the gripper. "
    "put the yellow block in the bowl; lift the cube onto the table; rotate the wrist."
)


@dataclass(frozen=True)
class VLMShape:
    """Backbone shapes; `image_size` and `patch_size` [px]."""

    text_hidden: int
    text_layers: int
    text_heads: int
    text_kv_heads: int
    head_dim: int
    text_intermediate: int
    vocab_size: int
    vision_hidden: int
    vision_layers: int
    vision_heads: int
    vision_intermediate: int
    image_size: int
    patch_size: int
    scale_factor: int
    tokenizer_vocab: int  # size of the BPE built here (<= vocab_size)

    def __post_init__(self) -> None:
        patches = self.image_size // self.patch_size
        if self.image_size % self.patch_size or patches % self.scale_factor:
            raise ValueError(
                f"image_size/patch_size ({self.image_size}/{self.patch_size}) must be a whole "
                f"number divisible by scale_factor {self.scale_factor}"
            )
        if self.tokenizer_vocab > self.vocab_size:
            raise ValueError(f"tokenizer_vocab {self.tokenizer_vocab} > vocab {self.vocab_size}")

    @property
    def image_seq_len(self) -> int:
        """Tokens per image after pixel shuffle."""
        return (self.image_size // self.patch_size) ** 2 // self.scale_factor**2


SIZES: Final = {
    "tiny": VLMShape(64, 4, 4, 2, 16, 128, 512, 32, 2, 2, 64, 64, 16, 2, 512),
    "small": VLMShape(64, 4, 4, 2, 16, 128, 512, 64, 2, 4, 128, 128, 8, 2, 512),
    # small's shapes on the renders at full resolution: 256 px in 16 px patches (same tokens)
    "small-256": VLMShape(64, 4, 4, 2, 16, 128, 512, 64, 2, 4, 128, 256, 16, 2, 512),
    # SmolVLM2-500M-Video-Instruct
    "full": VLMShape(960, 32, 15, 5, 64, 2560, 49280, 768, 12, 12, 3072, 512, 16, 4, 512),
}
#: SmolVLA settings per size (tiny and small: fast policies; full: lerobot's defaults).
POLICY_SETTINGS: Final[dict[str, dict[str, Any]]] = {
    "tiny": {"num_vlm_layers": 4, "chunk_size": 50, "n_action_steps": 50, "num_steps": 4},
    "small": {"num_vlm_layers": 4, "chunk_size": 50, "n_action_steps": 50, "num_steps": 10},
    "small-256": {"num_vlm_layers": 4, "chunk_size": 50, "n_action_steps": 50, "num_steps": 10},
    "full": {"num_vlm_layers": 16, "chunk_size": 50, "n_action_steps": 50, "num_steps": 10},
}


def built_size(vlm_dir: str | Path) -> tuple[str, int] | None:
    """(size, build version) of a SmolVLM directory `build_smolvlm_dir` names, from its name
    (`smolvlm-<size>-v<version>`); None for any other directory (e.g. a hub model's)."""
    m = re.fullmatch(rf"smolvlm-({'|'.join(map(re.escape, SIZES))})-v(\d+)", Path(vlm_dir).name)
    return None if m is None else (m.group(1), int(m.group(2)))


def _unknown_size(size: str) -> ValueError:
    return ValueError(f"unknown SmolVLM size {size!r}; choose one of {sorted(SIZES)}")


def _build_tokenizer(vocab_size: int) -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    specials = list(dict.fromkeys(SPECIAL_TOKENS.values()))
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator([_TOKENIZER_CORPUS], trainer=trainer)
    named = {k: SPECIAL_TOKENS[k] for k in ("pad_token", "bos_token", "eos_token")}
    extra = {k: v for k, v in SPECIAL_TOKENS.items() if k not in named}
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, model_max_length=8192, extra_special_tokens=extra, **named
    )


def build_smolvlm_dir(size: str = "tiny", cache_dir: str | Path | None = None) -> Path:
    """A SmolVLM directory for `vlm_model_name` (built once, then reused from `cache_dir`)."""
    if size not in SIZES:
        raise _unknown_size(size)
    shape = SIZES[size]
    out = Path(cache_dir or DEFAULT_CACHE) / f"smolvlm-{size}-v{BUILD_VERSION}"
    if (out / "complete").is_file():
        return out
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    tokenizer = _build_tokenizer(shape.tokenizer_vocab)
    for attr in ("image_token", "fake_image_token", "global_image_token"):
        if getattr(tokenizer, attr + "_id", None) is None:
            raise RuntimeError(f"tokenizer lacks the special token attribute {attr}_id")
    text = LlamaConfig(
        vocab_size=shape.vocab_size,
        hidden_size=shape.text_hidden,
        intermediate_size=shape.text_intermediate,
        num_hidden_layers=shape.text_layers,
        num_attention_heads=shape.text_heads,
        num_key_value_heads=shape.text_kv_heads,
        head_dim=shape.head_dim,
        max_position_embeddings=8192,
        rms_norm_eps=1e-5,
        rope_theta=100000.0,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        tie_word_embeddings=False,
    )
    vision = SmolVLMVisionConfig(
        hidden_size=shape.vision_hidden,
        intermediate_size=shape.vision_intermediate,
        num_hidden_layers=shape.vision_layers,
        num_attention_heads=shape.vision_heads,
        image_size=shape.image_size,
        patch_size=shape.patch_size,
    )
    config = SmolVLMConfig(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        scale_factor=shape.scale_factor,
        image_token_id=tokenizer.image_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
    config.save_pretrained(tmp)
    edge = {"longest_edge": shape.image_size}
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(
            size=edge, max_image_size=edge, do_image_splitting=False
        ),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(size=edge, max_image_size=edge),
        image_seq_len=shape.image_seq_len,
    )
    processor.save_pretrained(tmp)  # writes the tokenizer files too
    tokenizer.save_pretrained(tmp)
    (tmp / "complete").write_text(json.dumps({"size": size, "version": BUILD_VERSION}))
    if out.exists():  # another process finished first
        shutil.rmtree(tmp)
        return out
    tmp.rename(out)
    return out


def scene_policy_features(
    cameras: tuple[str, ...] = CAMERAS, image_size: int = 256
) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """(inputs, outputs) of a policy for this scene: state [6], images (3, H, W), action [6]."""
    inputs = {STATE: PolicyFeature(type=FeatureType.STATE, shape=(6,))}
    for cam in cameras:
        inputs[image_key(cam)] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(3, image_size, image_size)
        )
    return inputs, {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(6,))}


def make_smolvla_config(
    vlm_dir: str | Path,
    size: str = "tiny",
    cameras: tuple[str, ...] = CAMERAS,
    image_size: int = 256,
    device: str = "cpu",
    **overrides: Any,
) -> SmolVLAConfig:
    """A `SmolVLAConfig` for this scene on the local VLM `vlm_dir` (no hub, no weights)."""
    if size not in SIZES:
        raise _unknown_size(size)
    res = SIZES[size].image_size
    inputs, outputs = scene_policy_features(cameras, image_size)
    kwargs: dict[str, Any] = {
        **POLICY_SETTINGS[size],
        "vlm_model_name": str(vlm_dir),
        "load_vlm_weights": False,
        "push_to_hub": False,
        "device": device,
        "resize_imgs_with_padding": (res, res),
        "input_features": inputs,
        "output_features": outputs,
        **overrides,
    }
    return SmolVLAConfig(**kwargs)


def neutral_stats(
    cameras: tuple[str, ...] = CAMERAS,
) -> dict[str, dict[str, np.ndarray]]:
    """Normalization stats without a dataset: joints centred on their range (std = range / 4).

    Images keep identity normalization in SmolVLA; their stats are listed for completeness.
    """
    lim = so100_limits()  # (6, 2) SO-100 units
    lo, hi = lim[:, 0].astype(np.float32), lim[:, 1].astype(np.float32)
    joint = {"mean": (lo + hi) / 2, "std": (hi - lo) / 4, "min": lo, "max": hi}
    stats: dict[str, dict[str, np.ndarray]] = {STATE: dict(joint), ACTION: dict(joint)}
    for cam in cameras:
        stats[image_key(cam)] = {
            "mean": np.full((3, 1, 1), 0.5, np.float32),
            "std": np.full((3, 1, 1), 0.25, np.float32),
            "min": np.zeros((3, 1, 1), np.float32),
            "max": np.ones((3, 1, 1), np.float32),
        }
    return stats


def make_random_policy(
    config: SmolVLAConfig,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    seed: int = 0,
) -> tuple[SmolVLAPolicy, PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """A random-weight `SmolVLAPolicy` and its lerobot pre/post processors (with `dataset_stats`,
    e.g. `LeRobotDatasetMetadata.stats`, or `neutral_stats()` when None)."""
    torch.manual_seed(seed)
    stats = dataset_stats if dataset_stats is not None else neutral_stats()
    policy = SmolVLAPolicy(config)
    policy.eval()
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=stats)
    return policy, pre, post


def save_pretrained_model(
    out_dir: str | Path,
    policy: SmolVLAPolicy,
    preprocessor: PolicyProcessorPipeline,
    postprocessor: PolicyProcessorPipeline,
) -> Path:
    """Write a lerobot `pretrained_model` directory (config, weights, processors)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    return out


def build_random_pretrained(
    out_dir: str | Path,
    size: str = "tiny",
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    cache_dir: str | Path | None = None,
    seed: int = 0,
    **overrides: Any,
) -> Path:
    """One call: local VLM dir -> config -> random policy -> `pretrained_model` at `out_dir`."""
    vlm = build_smolvlm_dir(size, cache_dir)
    config = make_smolvla_config(vlm, size, **overrides)
    policy, pre, post = make_random_policy(config, dataset_stats, seed)
    return save_pretrained_model(out_dir, policy, pre, post)


def predict_chunk(
    policy: SmolVLAPolicy,
    preprocessor: PolicyProcessorPipeline,
    postprocessor: PolicyProcessorPipeline,
    state: np.ndarray,
    images: dict[str, np.ndarray],
    task: str,
) -> np.ndarray:
    """One action chunk (chunk_size, 6) in SO-100 units from `state` (6,) and uint8
    (H, W, 3) `images` keyed by camera name."""
    obs: dict[str, Any] = {STATE: torch.as_tensor(np.asarray(state, np.float32)), "task": task}
    for cam, img in images.items():
        obs[image_key(cam)] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1) / 255.0
    with torch.inference_mode():
        batch = preprocessor(obs)
        chunk = policy.predict_action_chunk(batch)  # (1, chunk, 6) normalized
        out = postprocessor(chunk)
    return out[0].cpu().numpy()


__all__ = [
    "DEFAULT_CACHE",
    "SIZES",
    "VLMShape",
    "build_random_pretrained",
    "build_smolvlm_dir",
    "make_random_policy",
    "make_smolvla_config",
    "neutral_stats",
    "predict_chunk",
    "save_pretrained_model",
    "scene_policy_features",
]
