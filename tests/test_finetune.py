"""Finetuning through `FinetuneJob` (lerobot-train in a subprocess, offline, tiny SmolVLA):
it trains and the checkpoint loads; no episodes, a busy lock and Cancel behave as users expect."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.train.data import complete_checkpoints
from policy.train.job import (
    FinetuneBusy,
    FinetuneJob,
    FinetuneRequest,
    NoEpisodesError,
    finetune_running,
    parse_step,
)
from tests.test_train_offline import synthetic_images, write_dataset


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 50 frames: one whole 50-action chunk (fewer is refused, below)
    return write_dataset(tmp_path_factory.mktemp("data"), "two_eps", episodes=2, ticks=50)


def _request(datasets: tuple[Path, ...], out: Path, cache: Path, **kw) -> FinetuneRequest:
    args = {"policy": "tiny", "steps": 5, "batch_size": 2, "out_dir": out, "cache_dir": cache}
    return FinetuneRequest(datasets=datasets, **{**args, **kw})


def test_parse_step_reads_lerobot_metrics_lines() -> None:
    line = "INFO 2026 ot_train.py:641 step:7 smpl:14 ep:1 epch:0.5 loss:0.123 grdn:6.1 lr:9e-05"
    assert parse_step(line) == (7, 0.123)
    assert parse_step("step:2K smpl:4K ep:3 epch:1.00 loss:1.5e-02 grdn:1") == (2000, 0.015)
    assert parse_step("INFO Creating dataset") is None


def test_steps_past_1000_are_counted_not_rounded() -> None:
    """lerobot prints `step:2K` for every step from 1500 to 2499: the progress bar, the ETA
    and the loss plot's x axis would stand still for 1000 steps."""
    from policy.train.trainer import exact_step

    lines = [f"step:{s} smpl:8 ep:1 epch:0.1 loss:0.5 grdn:1" for s in ("998", "999", "1K", "1K")]
    lines += ["step:2K smpl:16K ep:9 epch:3.0 loss:0.25 grdn:1"]
    step = None
    seen = []
    for line in lines:
        parsed = parse_step(line)
        assert parsed is not None
        step = exact_step(parsed[0], step, log_freq=1)
        seen.append(step)
    assert seen == [998, 999, 1000, 1001, 1002]
    assert exact_step(2000, None, 1) == 2000  # a first line past 1000: the best there is


def test_no_episodes_is_refused_before_starting(tmp_path: Path, cache: Path) -> None:
    empty = tmp_path / "empty"
    (empty / "meta").mkdir(parents=True)
    info = {"total_episodes": 0, "total_frames": 0, "fps": 30, "features": {}}
    (empty / "meta" / "info.json").write_text(json.dumps(info))
    lock = tmp_path / "lock"
    for datasets, message in [
        ((), "no dataset given"),
        ((tmp_path / "missing",), "no dataset at"),
        ((empty,), "has no episodes"),
    ]:
        job = FinetuneJob(_request(datasets, tmp_path / "out", cache), lock_path=lock)
        with pytest.raises(NoEpisodesError, match=message):
            job.start()
    assert not (tmp_path / "out").exists() and finetune_running(lock) is None


def test_cli_refuses_no_episodes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from app.cli.main import main

    code = main(["finetune", "--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert code == 2 and "record some demos first" in capsys.readouterr().err


def test_an_incomplete_dataset_is_refused_with_what_it_lacks(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A dataset lerobot cannot load locally (files lost after a crash or by hand) would send
    lerobot to the Hugging Face hub for `local/<name>`; finetune and diagnose say what is
    missing instead, and the dataset on disk is left as it is."""
    import shutil

    from app.cli.main import main
    from policy.data.integrity import missing_parts

    root = write_dataset(tmp_path / "data", "cut", episodes=2, ticks=6)
    assert missing_parts(root) == []
    video = next((root / "videos").rglob("*.mp4"))
    backup = tmp_path / "video.mp4"
    shutil.copy(video, backup)
    video.unlink()
    out = tmp_path / "run"
    assert main(["finetune", "--dataset", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is incomplete" in err and video.relative_to(root).as_posix() in err, err
    assert main(["diagnose", "--policy", "tiny", "--dataset", str(root)]) == 2
    assert "is incomplete" in capsys.readouterr().err
    assert not out.exists() and (root / "meta" / "info.json").is_file()
    shutil.copy(backup, video)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] = 3  # an episode counted whose rows were never written
    (root / "meta" / "info.json").write_text(json.dumps(info))
    assert missing_parts(root) == [
        "meta/episodes/ lacks episode(s) 2 of 3 (info.json counts 3)",
        "the data files lack episode(s) 2 of 3",
    ]


def test_too_few_frames_for_one_chunk_is_refused_with_what_to_record(
    tmp_path: Path, cache: Path, capsys: pytest.CaptureFixture
) -> None:
    """lerobot pads a chunk past an episode's end and leaves the padding out of the loss:
    with no episode as long as one chunk, the end of every chunk is never trained, yet the
    robot executes it. One long enough episode among short ones is enough."""
    from app.cli.main import main
    from policy.train.data import FinetuneError, check_chunk, check_datasets

    short = write_dataset(tmp_path / "data", "short", episodes=2, ticks=20)
    job = FinetuneJob(_request((short,), tmp_path / "out", cache), lock_path=tmp_path / "lock")
    with pytest.raises(FinetuneError, match="too few frames for one action chunk") as e:
        job.start()
    assert "has 20 frames (0.7 s at 30 Hz)" in str(e.value)
    assert "chunks of 50 actions" in str(e.value) and "at least 1.7 s" in str(e.value)
    out = tmp_path / "cli_out"
    assert main(["finetune", "--dataset", str(short), "--out", str(out)]) == 2
    assert "too few frames for one action chunk" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not out.exists()
    long = write_dataset(tmp_path / "data", "long", episodes=1, ticks=50)
    check_chunk(check_datasets([short, long]), 50)  # no error


def _with_info(root: Path, **changes: object) -> Path:
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info.update(changes)
    info_path.write_text(json.dumps(info))
    return root


def test_datasets_of_mixed_fps_or_cameras_are_refused_naming_both(
    tmp_path: Path, cache: Path
) -> None:
    from policy.data.writer import DatasetWriter
    from policy.train.data import FinetuneError

    data = tmp_path / "data"
    ours = write_dataset(data, "ours", episodes=1, ticks=50)
    at_15 = _with_info(write_dataset(data, "at_15", episodes=1, ticks=50), fps=15)
    writer = DatasetWriter(data, "top_only", cameras=("top",))
    state = np.zeros(6, np.float32)
    frames = [(state, state + 1.0, {"top": synthetic_images(t)["top"]}) for t in range(50)]
    writer.write_episode(frames, "move the arm")
    for other, theirs in ((at_15, "fps 15"), (writer.root, "cameras ('top',)")):
        request = _request((ours, other), tmp_path / "out", cache)
        job = FinetuneJob(request, lock_path=tmp_path / "lock")
        with pytest.raises(FinetuneError, match="datasets differ") as e:
            job.start()
        msg = str(e.value)
        assert "has fps 30, cameras ('top', 'wrist')" in msg and theirs in msg, msg
        assert other.name in msg
    assert not (tmp_path / "out").exists()


def test_a_dataset_or_base_whose_features_do_not_fit_is_refused(
    dataset: Path, tmp_path: Path, cache: Path
) -> None:
    """A dataset whose state is not the SO-100's 6 joints, and a base checkpoint whose state
    input differs from the dataset's, are refused before anything trains."""
    import shutil

    from policy.smolvla.checkpoint import CheckpointMismatch
    from policy.smolvla.offline import build_random_pretrained
    from policy.train.data import FinetuneError

    seven = tmp_path / "seven"
    shutil.copytree(dataset, seven)
    info = json.loads((seven / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["shape"] = [7]
    _with_info(seven, features=info["features"])
    job = FinetuneJob(_request((seven,), tmp_path / "out", cache), lock_path=tmp_path / "lock")
    with pytest.raises(FinetuneError, match=r"'observation.state' has shape \(7,\)"):
        job.start()

    base = build_random_pretrained(tmp_path / "base" / "pretrained_model", "tiny", cache_dir=cache)
    config = json.loads((base / "config.json").read_text())
    config["input_features"]["observation.state"]["shape"] = [7]
    (base / "config.json").write_text(json.dumps(config))
    request = _request((dataset,), tmp_path / "out", cache, policy=str(base))
    with pytest.raises(CheckpointMismatch, match=r"state dim is \(7,\), the SO-100 scene"):
        FinetuneJob(request, lock_path=tmp_path / "lock").start()
    assert not (tmp_path / "out").exists() and finetune_running(tmp_path / "lock") is None


@pytest.mark.slow
def test_finetune_five_steps_and_the_checkpoint_loads(
    dataset: Path, cache: Path, tmp_path: Path
) -> None:
    from lerobot.policies.smolvla import SmolVLAPolicy

    from policy.smolvla.backend import SmolVLABackend
    from policy.types import Observation

    out = tmp_path / "run"
    job = FinetuneJob(_request((dataset,), out, cache, lr=3e-4), lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(600)
    assert p.state == "done", f"{p.error}\n" + "\n".join(p.log_tail)
    config = json.loads((p.checkpoint / "config.json").read_text())
    assert config["optimizer_lr"] == pytest.approx(3e-4)  # --lr beats the recipe's
    assert p.step == 5 and [s for s, _ in p.loss] == [1, 2, 3, 4, 5] and p.eta_s == 0.0
    assert all(np.isfinite(loss) for _, loss in p.loss)
    assert p.checkpoint == out / "checkpoints" / "last" / "pretrained_model"
    policy = SmolVLAPolicy.from_pretrained(p.checkpoint)
    assert policy.config.input_features.keys() >= {
        "observation.images.top",
        "observation.images.wrist",
    }
    backend = SmolVLABackend.load(out)  # the run dir is enough
    state = np.array([1.0, -1.0, 2.0, 0.0, 5.0, 50.0])
    chunk = backend.infer(Observation(0, state, "move the arm 0", synthetic_images(0)))
    assert chunk.actions.shape == (50, 6)
    assert finetune_running(tmp_path / "lock") is None


@pytest.mark.slow
def test_a_finetune_passes_on_the_async_settings_its_base_names_and_blends_with_it(
    dataset: Path, cache: Path, tmp_path: Path
) -> None:
    """A base whose card names g, the aggregate and the noise scale (as the starter's does):
    the checkpoints trained from it name them too, so `eval` and a hot swap run them as the
    base ran. Asked for a blend (the few-shot recipe's from the starter), the run's policy is
    the weighted mean of the base and the last checkpoint, in `OUT/blended`, which `OUT`
    resolves to, with the same card settings."""
    from safetensors.torch import load_file

    from policy.runtime.controller import AsyncConfig
    from policy.smolvla.checkpoint import (
        BLENDED,
        read_async_settings,
        read_noise_scale,
        resolve_checkpoint,
        write_async_card,
    )
    from policy.smolvla.offline import build_random_pretrained

    base = build_random_pretrained(tmp_path / "base", "tiny", cache_dir=cache)
    settings = AsyncConfig(threshold=0.9, aggregate="latest_only")
    write_async_card(base, settings, "a base with a card", noise_scale=0.0)
    out = tmp_path / "run"
    request = _request(
        (dataset,), out, cache, policy=str(base), steps=2, batch_size=1, blend=0.75, lr=1e-2
    )
    job = FinetuneJob(request, lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(600)
    assert p.state == "done", f"{p.error}\n" + "\n".join(p.log_tail)
    saved = sorted(out.glob("checkpoints/[0-9]*/pretrained_model"))
    assert saved and all(read_async_settings(c) == settings for c in saved)
    assert all(read_noise_scale(c) == 0.0 for c in saved)
    last = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((last / "card.json").read_text())["what"] == f"finetuned from {base}"

    assert p.checkpoint == out / BLENDED == resolve_checkpoint(out)
    assert read_async_settings(p.checkpoint) == settings and read_noise_scale(p.checkpoint) == 0
    card = json.loads((p.checkpoint / "card.json").read_text())
    assert card["blend"]["share"] == 0.75 and card["blend"]["base"] == str(base)
    a, b, mix = (load_file(str(d / "model.safetensors")) for d in (base, last, p.checkpoint))
    moved = [k for k in a if not torch.equal(a[k], b[k])]
    assert moved, "the finetune trained nothing"
    for k in moved:
        torch.testing.assert_close(mix[k], 0.25 * a[k] + 0.75 * b[k])


def test_a_merged_dataset_is_refused_for_a_second_merge_with_why(tmp_path: Path) -> None:
    """A finetune's `RUN.dataset` (lerobot's merge of its datasets) trains alone, but merged
    again with another lerobot 0.6.1 fails on files it lists and lacks: the finetune is
    refused before it starts, naming the dataset and what to train on instead."""
    from policy.train.data import FinetuneError, check_datasets, merge_datasets

    a, b, c = (write_dataset(tmp_path / "data", n, episodes=2, ticks=6) for n in "abc")
    infos = check_datasets([a, b])  # plain recordings merge
    merged = merge_datasets(infos, tmp_path / "runs" / "r1.dataset")
    assert check_datasets([merged])[0].episodes == 4  # alone: trained on as it is
    with pytest.raises(FinetuneError, match="written by a merge") as e:
        check_datasets([merged, c])
    assert "r1.dataset" in str(e.value) and "datasets it was merged from" in str(e.value)


@pytest.mark.slow
@pytest.mark.parametrize("train_backbone", [True, False])
def test_train_backbone_overrides_what_the_base_froze(
    dataset: Path, cache: Path, tmp_path: Path, train_backbone: bool
) -> None:
    """`finetune --train-backbone` on a checkpoint base (which keeps its own freezing by
    default) trains the VLM too, `--no-train-backbone` freezes it: what lerobot-train saved in
    the new checkpoint's config says so, and its VLM weights moved only when trained."""
    from safetensors.numpy import load_file

    from policy.smolvla.offline import build_random_pretrained

    base = build_random_pretrained(tmp_path / "base", "tiny", cache_dir=cache)
    out = tmp_path / "run"
    request = _request(
        (dataset,), out, cache, policy=str(base), steps=3, batch_size=1,
        train_backbone=train_backbone, lr=1e-2,
    )  # fmt: skip
    job = FinetuneJob(request, lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(600)
    assert p.state == "done", f"{p.error}\n" + "\n".join(p.log_tail)
    config = json.loads((p.checkpoint / "config.json").read_text())
    assert config["freeze_vision_encoder"] is (not train_backbone)
    assert config["train_expert_only"] is (not train_backbone)
    before, after = (
        load_file(base / "model.safetensors"),
        load_file(p.checkpoint / "model.safetensors"),
    )
    vision = [k for k in before if "vision_model" in k and k.endswith("weight")]
    assert vision
    moved = any(not np.array_equal(before[k], after[k]) for k in vision)
    assert moved is train_backbone


@pytest.mark.slow
def test_cancel_keeps_checkpoints_and_a_second_finetune_is_refused(
    dataset: Path, cache: Path, tmp_path: Path
) -> None:
    from policy.smolvla.backend import SmolVLABackend

    lock, out = tmp_path / "lock", tmp_path / "long"
    job = FinetuneJob(
        _request((dataset,), out, cache, steps=100_000, save_freq=3, batch_size=1), lock_path=lock
    )
    job.start()
    second = FinetuneJob(_request((dataset,), tmp_path / "other", cache), lock_path=lock)
    with pytest.raises(FinetuneBusy, match="already running"):
        second.start()
    deadline = time.monotonic() + 600
    while not complete_checkpoints(out) and time.monotonic() < deadline:
        assert not job.progress().finished, job.progress().log_tail
        time.sleep(0.5)
    assert complete_checkpoints(out), "no checkpoint within 600 s"
    p = job.cancel()
    assert p.state == "cancelled" and 3 <= p.step < 100_000
    kept = complete_checkpoints(out)
    assert kept and p.checkpoint is not None
    for ckpt in (kept[0], p.checkpoint):
        assert SmolVLABackend.load(ckpt).chunk_size == 50
    assert finetune_running(lock) is None and not (tmp_path / "other").exists()


def test_use_base_stats_rewrites_only_the_snapshot_and_keeps_what_it_replaced(
    tmp_path: Path, cache: Path
) -> None:
    from policy.features import ACTION, STATE
    from policy.smolvla.offline import build_random_pretrained
    from policy.train.norm import StatsMismatch, base_stats, use_base_stats

    snap = write_dataset(tmp_path / "data", "snap", episodes=1, ticks=6)
    before = json.loads((snap / "meta" / "stats.json").read_text())
    base = build_random_pretrained(tmp_path / "base", "tiny", cache_dir=cache)
    use_base_stats(base, snap)
    after = json.loads((snap / "meta" / "stats.json").read_text())
    kept = base_stats(base)
    for key in (STATE, ACTION):
        assert after[key]["mean"] == kept[key]["mean"] != before[key]["mean"]
        assert after[key]["std"] == kept[key]["std"]
    assert after["observation.images.top"] == before["observation.images.top"]
    source = json.loads((snap / "meta" / "stats_source.json").read_text())
    assert source["stats"] == "base" and source["replaced"][STATE] == before[STATE]
    other = write_dataset(tmp_path / "data", "seven", episodes=1, ticks=6)
    stats = json.loads((other / "meta" / "stats.json").read_text())
    stats[STATE]["mean"] = [0.0] * 7
    (other / "meta" / "stats.json").write_text(json.dumps(stats))
    with pytest.raises(StatsMismatch, match="shape"):
        use_base_stats(base, other)


@pytest.mark.slow
@pytest.mark.parametrize("norm_stats", [None, "demos"])
def test_a_finetune_from_a_checkpoint_keeps_its_stats_unless_asked_for_the_demos(
    dataset: Path, cache: Path, tmp_path: Path, norm_stats: str | None
) -> None:
    """lerobot-train normalises with the training data's stats; from a checkpoint base the
    new checkpoint has the base's (ten demos would shift every joint: `policy.train.norm`),
    with `norm_stats='demos'` the dataset's; the user's dataset is never rewritten."""
    from policy.features import ACTION, STATE
    from policy.smolvla.offline import build_random_pretrained
    from policy.train.norm import base_stats

    base = build_random_pretrained(tmp_path / "base", "tiny", cache_dir=cache)
    recorded = (dataset / "meta" / "stats.json").read_text()
    out = tmp_path / "run"
    request = _request(
        (dataset,), out, cache, policy=str(base), steps=1, batch_size=1, norm_stats=norm_stats
    )
    job = FinetuneJob(request, lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(600)
    assert p.state == "done", f"{p.error}\n" + "\n".join(p.log_tail)
    assert (dataset / "meta" / "stats.json").read_text() == recorded
    demos = json.loads(recorded)
    want = base_stats(base) if norm_stats is None else demos
    got = base_stats(p.checkpoint)
    for key in (STATE, ACTION):
        assert np.allclose(got[key]["mean"], want[key]["mean"], atol=1e-4)
        assert np.allclose(got[key]["std"], want[key]["std"], atol=1e-4)
    assert not np.allclose(base_stats(base)[STATE]["mean"], demos[STATE]["mean"], atol=1e-2)
