"""The lerobot-train command and log lines a finetune relies on: the periodic sim evaluation's
result, and `accelerate launch` (tested with one CPU process, as a GPU box runs several)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from policy.train.job import FinetuneError, FinetuneJob, FinetuneRequest
from policy.train.request import eval_args
from policy.train.trainer import parse_eval, parse_step, trainer_command
from tests.test_train_offline import write_dataset

#: Lines as lerobot 0.6.1's lerobot_train.py logs them (logging.info("Suite %s aggregated: %s")).
EVAL_LINES = (
    "INFO 2026-12-16 16:00:01 ot_train.py:718 Eval policy at step 200",
    "INFO 2026-12-16 16:00:40 ot_train.py:738 Suite per_task aggregated: [{'task_group': "
    "'pick_place(red)', 'task_id': 0, 'metrics': {'pc_success': 99.0}}]",
    "INFO 2026-12-16 16:00:40 ot_train.py:738 Suite overall aggregated: {'avg_sum_reward': "
    "0.0, 'avg_max_reward': 0.0, 'pc_success': 40.0, 'n_episodes': 5, 'eval_s': 39.1}",
)


def test_the_eval_lines_give_the_step_and_the_overall_success() -> None:
    got = [parse_eval(line) for line in EVAL_LINES]
    assert got == [("start", 200), None, ("result", 0.4)]  # per_task is not the overall rate
    nan = "Suite overall aggregated: {'avg_sum_reward': nan, 'pc_success': nan, 'n_episodes': 0}"
    result = parse_eval(nan)
    assert result is not None and result[1] != result[1]  # NaN: no episodes ran
    assert parse_step("step:1K smpl:8K ep:10 epch:1.0 loss:0.151 grdn:1.1") == (1000, 0.151)


def test_eval_args_point_lerobot_train_at_our_env() -> None:
    req = FinetuneRequest(
        datasets=(Path("d"),), policy="tiny", steps=10, batch_size=2, out_dir=Path("o"),
        eval_freq=5, eval_episodes=3, eval_task="pick_place(red)",
    )  # fmt: skip
    assert eval_args(req) == [
        "--env.type=so100_tabletop",
        "--env.task=pick_place(red)",
        "--env_eval_freq=5",
        "--eval.n_episodes=3",
        "--eval.batch_size=1",
        "--seed=1000",
    ]
    with pytest.raises(FinetuneError, match="needs a task"):
        FinetuneRequest(datasets=(Path("d"),), policy="tiny", steps=10, batch_size=2,
                        out_dir=Path("o"), eval_freq=5)  # fmt: skip


def test_accelerate_command_lines() -> None:
    assert trainer_command()[0].endswith("lerobot-train")
    cpu = trainer_command(1, "cpu")
    assert cpu[:3] == [sys.executable, "-m", "accelerate.commands.launch"] and "--cpu" in cpu
    gpus = trainer_command(4, "cuda")
    assert "--multi_gpu" in gpus and gpus[gpus.index("--num_processes") + 1] == "4"


@pytest.mark.slow
def test_accelerate_launch_with_one_process_trains_two_steps(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", "two_eps", episodes=2, ticks=50)
    req = FinetuneRequest(
        datasets=(data,), policy="tiny", steps=2, batch_size=2, out_dir=tmp_path / "run",
        cache_dir=tmp_path / "cache", num_processes=1,
    )  # fmt: skip
    job = FinetuneJob(req, lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(900)
    assert p.state == "done", (p.error, p.log_tail[-15:])
    assert job.command is not None and "accelerate.commands.launch" in job.command
    assert [s for s, _ in p.loss] == [1, 2]
    assert p.checkpoint is not None and (p.checkpoint / "model.safetensors").is_file()


@pytest.mark.slow
def test_a_finetune_with_eval_freq_records_an_evaluation_in_the_sim(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", "two_eps", episodes=2, ticks=50)
    req = FinetuneRequest(
        datasets=(data,), policy="tiny", steps=2, batch_size=2, out_dir=tmp_path / "run",
        cache_dir=tmp_path / "cache", eval_freq=2, eval_episodes=1, eval_task="pick_place",
        extra_args=("--env.episode_length=15",),  # 0.5 s of sim: the check, not the skill
    )  # fmt: skip
    job = FinetuneJob(req, lock_path=tmp_path / "lock")
    job.start()
    p = job.wait(900)
    assert p.state == "done", (p.error, p.log_tail[-15:])
    assert len(p.success) == 1 and p.success[0][0] == 2  # lerobot-train's eval, parsed
    assert 0.0 <= p.success[0][1] <= 1.0 and not p.evaluating
    assert (tmp_path / "run" / "eval").is_dir()  # its videos, under the run
