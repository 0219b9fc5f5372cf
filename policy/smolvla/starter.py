"""The starter policy: a small SmolVLA trained by this project, shipped with it (about 2 MB).

Trained offline on this kind of CPU, on scripted-expert demos of `pick_place` in every colour
and of `stack(red,blue)`: first a `pick_place` starter (`benchmarks/learning_starter.py`: a
vision encoder pretrained on labelled sim renders by `smolvla-playground pretrain`, then
`lerobot-train` on demos from home and from recovery starts, `demos --start recovery`), then
`benchmarks/starter_chain.py` (stack demos, DAgger rounds from the policy's own states,
`demos --start policy`, both tasks together, the VLM trained too). What it scores is in
`MODEL_DIR/card.json` and benchmarks/README.md. The shipped config names the SmolVLM
directory of the machine that trained it (in `config.json` and as the tokenizer of
`policy_preprocessor.json`), so `starter_checkpoint()` makes a copy that names this machine's
(built offline) in both.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Final

from policy.smolvla.checkpoint import CheckpointError
from policy.smolvla.offline import DEFAULT_CACHE, build_smolvlm_dir, built_size

MODEL_DIR: Final = Path(__file__).with_name("starter_model")  # a lerobot `pretrained_model`
PREPROCESSOR: Final = "policy_preprocessor.json"  # lerobot's name for the input pipeline


def _digest(directory: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(directory.iterdir()):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def starter_checkpoint(cache_dir: str | Path | None = None) -> Path:
    """A loadable copy of the shipped starter (`pretrained_model` dir) in `cache_dir`."""
    if not (MODEL_DIR / "model.safetensors").is_file():
        raise CheckpointError(f"the starter policy is missing from this install ({MODEL_DIR})")
    base = Path(cache_dir or DEFAULT_CACHE)
    out = base / f"smolvla-starter-{_digest(MODEL_DIR)}"
    if (out / "model.safetensors").is_file():
        return out
    config = json.loads((MODEL_DIR / "config.json").read_text())
    built = built_size(str(config.get("vlm_model_name", "")))
    if built is None:
        raise CheckpointError(
            f"the starter's config names no SmolVLM this project builds: "
            f"{config.get('vlm_model_name')!r}"
        )
    trained_on = config["vlm_model_name"]
    config["vlm_model_name"] = str(build_smolvlm_dir(built[0], base))
    tmp = base / f"{out.name}.tmp{os.getpid()}"
    shutil.copytree(MODEL_DIR, tmp, dirs_exist_ok=True)
    (tmp / "config.json").write_text(json.dumps(config, indent=4))
    pre = json.loads((MODEL_DIR / PREPROCESSOR).read_text())
    for step in pre["steps"]:
        if step.get("config", {}).get("tokenizer_name") == trained_on:
            step["config"]["tokenizer_name"] = config["vlm_model_name"]
    (tmp / PREPROCESSOR).write_text(json.dumps(pre, indent=2))
    if out.exists():  # another process finished first
        shutil.rmtree(tmp)
    else:
        tmp.rename(out)
    return out


__all__ = ["MODEL_DIR", "starter_checkpoint"]
