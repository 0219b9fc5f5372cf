"""A SmolVLA checkpoint hot-swapped into a running policy runtime drives the arm from an
instruction through the async queue; the catalogue lists checkpoints by label only."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from app.runtime.catalog import find_checkpoints, policy_choices, quick_eval
from app.runtime.policy_runtime import PolicyRuntime
from policy.expert.scripted import ScriptedExpert
from policy.runtime.controller import AsyncConfig
from policy.smolvla.backend import SmolVLABackend
from policy.smolvla.offline import build_random_pretrained
from scenes.env import TabletopEnv
from scenes.tasks import TaskSpec


def test_hot_swap_runs_an_instruction_through_the_queue(tmp_path: Path) -> None:
    ckpt = build_random_pretrained(tmp_path / "pm", "tiny", cache_dir=tmp_path)
    env = TabletopEnv()
    env.reset(0)
    runtime = PolicyRuntime(env.model, ScriptedExpert(env.model), AsyncConfig())
    try:
        runtime.run("put the red cube in the bin")
        for _ in range(3):  # the scripted expert is running
            env.step(runtime.driver.next_target(env))
        runtime.swap_policy(SmolVLABackend.load(ckpt, name="tiny-test"))
        assert runtime.policy.name == "tiny-test" and runtime.status().state != "running"
        runtime.run("wave at the camera")  # free text is fine for a learned policy
        start = env.joints().copy()
        deadline, moved = time.monotonic() + 300, 0
        while moved < 5 and time.monotonic() < deadline:
            target = runtime.driver.next_target(env)
            moved += target is not None
            env.step(target)
            if target is None:
                time.sleep(0.02)  # wait for the worker's chunk
        status = runtime.status()
        assert moved == 5, status
        assert status.error is None and status.chunks_received >= 1
        assert not np.allclose(env.joints(), start)
    finally:
        runtime.close()


def test_catalogue_lists_checkpoints_by_label(tmp_path: Path) -> None:
    data = tmp_path / "data"
    pm = data / "runs" / "r1" / "checkpoints" / "000002" / "pretrained_model"
    pm.mkdir(parents=True)
    for f in ("config.json", "model.safetensors"):
        (pm / f).write_text("{}")
    (pm.parent.parent / "last").symlink_to("000002")
    assert find_checkpoints(data) == {"runs/r1": data / "runs" / "r1"}
    choices = policy_choices(data)
    assert list(choices)[:3] == [
        "scripted (expert)",
        "starter (SmolVLA trained here)",
        "tiny (random SmolVLA)",
    ]
    assert choices["checkpoint: runs/r1"] == str(data / "runs" / "r1")
    shutil.rmtree(data / "runs")
    assert find_checkpoints(data) == {}


def test_quick_eval_of_the_expert() -> None:
    """The scripted expert puts the red cube in the bin on seed 0 (the deterministic sim gives
    the same episode every time), and the panel's numbers say so."""
    seen: list[tuple[int, bool]] = []
    r = quick_eval(
        "scripted",
        "put the red cube in the bin",
        episodes=1,
        seed=0,
        on_episode=lambda i, ok: seen.append((i, ok)),
    )
    task = TaskSpec.parse(r.task).build()
    assert r.task == "pick_place(red)" and r.episodes == 1 and seen == [(0, True)]
    assert r.successes == 1 and r.success_rate == 1.0
    assert 0.0 < r.mean_time_s < task.time_limit_s  # [s] sim time to success
    # positive control: the success is the expert's doing, not the scene's start
    env = TabletopEnv()
    env.reset(0)
    task.initialize_episode(env, np.random.default_rng(0))
    assert not task.success(env)
