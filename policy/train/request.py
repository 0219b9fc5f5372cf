"""What a finetune trains, checked at the boundary: `FinetuneRequest` (datasets, base, steps,
batch size, lr, what is normalised with, the blend with the base) and its defaults resolved
against the base (the few-shot recipe's lr and blend for the starter, the stats a checkpoint
base keeps), plus the lerobot-train
flags that follow from it alone (`backbone_args`, `eval_args`). `policy.train.job` runs it.
Steps are optimizer steps; the lr is the peak of lerobot's warm-up and cosine schedule.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from policy.smolvla.checkpoint import is_hub_id
from policy.train.args import SCRATCH_BASES
from policy.train.data import FinetuneError
from policy.train.norm import NORM_STATS, NormStats
from policy.train.recipe import FEW_SHOT, is_pretrain_base
from policy.train.trainer import ENV_TYPE


@dataclass(frozen=True)
class FinetuneRequest:
    """What to train: `datasets` dirs, the base `policy` (`tiny` | PATH | HUB_ID), `steps`
    optimizer steps at `batch_size`, into the new run dir `out_dir`."""

    datasets: tuple[Path, ...]
    policy: str
    steps: int
    batch_size: int
    out_dir: Path
    lr: float | None = None  # peak learning rate; None = the base's (`resolved_lr`)
    #: Train the VLM too (SigLIP and the SmolLM layers), not only the action expert: True
    #: unfreezes it, False freezes it, None keeps the base's (its recipe or its config).
    train_backbone: bool | None = None
    #: What state and action are normalised with (`policy.train.norm`): `base` keeps a
    #: checkpoint base's stats, `demos` takes the datasets' (lerobot's default); None: `base`
    #: for the starter or a finetuned PATH, `demos` from scratch, the Hub or a `pretrain` base.
    norm_stats: NormStats | None = None
    save_freq: int = 0  # [steps] between checkpoints; 0 = about 4 per run
    log_freq: int = 1  # [steps] between log lines (each gives a loss point)
    device: str = "cpu"
    cache_dir: Path | None = None  # where the tiny SmolVLM dir is built
    #: In-sim success while training: every `eval_freq` steps (0 = never) lerobot-train runs
    #: `eval_episodes` seeded episodes of `eval_task` (a task spec, e.g. `pick_place(red)`)
    #: in our env plugin, from seed `eval_seed` on (held out: the demos use low seeds).
    #: lerobot-train has one `--seed` for both, so `eval_seed` also seeds the training when
    #: `eval_freq` is set; its default is lerobot's own 1000, so the training is the same.
    eval_freq: int = 0
    eval_episodes: int = 5
    eval_task: str | None = None
    eval_seed: int = 1000
    #: The finetune's share of the run's policy, the rest the base's weights (WiSE-FT,
    #: `policy.smolvla.blend`, written to `OUT/blended`): 1 = none, None = the base's recipe's
    #: (`resolved_blend`). Needs a local checkpoint base.
    blend: float | None = None
    num_processes: int | None = None  # `accelerate launch` with this many processes (GPUs)
    extra_args: tuple[str, ...] = ()  # more lerobot-train arguments, last (e.g. `--env.*`)

    def __post_init__(self) -> None:
        if self.steps <= 0 or self.batch_size <= 0:
            raise FinetuneError(
                f"steps and batch size must be positive, got {self.steps}, {self.batch_size}"
            )
        if self.lr is not None and not (0.0 < self.lr < 1.0):  # also refuses NaN
            raise FinetuneError(f"learning rate must be in (0, 1), got {self.lr}")
        if self.save_freq < 0 or self.log_freq <= 0:
            raise FinetuneError(f"bad save_freq {self.save_freq} / log_freq {self.log_freq}")
        if self.eval_freq < 0 or self.eval_episodes < 1 or (self.num_processes or 1) < 1:
            raise FinetuneError(
                f"eval_freq must be >= 0 and eval_episodes, num_processes >= 1; got "
                f"{self.eval_freq}, {self.eval_episodes}, {self.num_processes}"
            )
        if self.eval_freq and self.eval_task is None:
            raise FinetuneError("an in-training evaluation needs a task, e.g. pick_place(red)")
        if self.blend is not None and not (0.0 <= self.blend <= 1.0):  # also refuses NaN
            raise FinetuneError(f"blend must be in [0, 1] (the finetune's share), got {self.blend}")
        if self.resolved_blend < 1.0 and (self.policy in SCRATCH_BASES or is_hub_id(self.policy)):
            raise FinetuneError(
                f"base {self.policy!r} has no local weights to blend with; use blend 1 (none)"
            )
        if self.norm_stats is not None and self.norm_stats not in NORM_STATS:
            raise FinetuneError(f"norm_stats must be one of {NORM_STATS}, got {self.norm_stats!r}")
        if self.norm_stats == "base" and (self.policy in SCRATCH_BASES or is_hub_id(self.policy)):
            raise FinetuneError(
                f"base {self.policy!r} has no local stats to keep (from scratch, or on the Hub "
                "for another robot); use norm_stats 'demos'"
            )

    @property
    def resolved_blend(self) -> float:
        """`blend`, or the shipped starter's few-shot recipe's (`FEW_SHOT.blend`); 1 (none) for
        any other base."""
        if self.blend is not None:
            return self.blend
        return FEW_SHOT.blend if self.policy == "starter" else 1.0

    @property
    def resolved_lr(self) -> float | None:
        """`lr`, or the shipped starter's few-shot recipe's (`FEW_SHOT.lr`: its config keeps
        the 3e-4 it was trained at, which undoes more of it); None: the base's own (a recipe's
        for a base from scratch, a checkpoint's config)."""
        if self.lr is not None:
            return self.lr
        return FEW_SHOT.lr if self.policy == "starter" else None

    @property
    def resolved_norm_stats(self) -> NormStats:
        """`norm_stats`, or the base's default: `base` for a checkpoint that learned actions
        under its stats (the starter, a finetune's PATH); `demos` from scratch, from the Hub
        (another robot's) and from a `pretrain` output (its action expert never trained)."""
        if self.norm_stats is not None:
            return self.norm_stats
        fresh = self.policy in SCRATCH_BASES or is_hub_id(self.policy)
        return "demos" if fresh or is_pretrain_base(self.policy) else "base"

    @property
    def checkpoint_every(self) -> int:
        return self.save_freq or max(1, self.steps // 4)


def backbone_args(train_backbone: bool | None) -> list[str]:
    """lerobot-train's freezing flags for `FinetuneRequest.train_backbone` (none for None:
    the base's own)."""
    if train_backbone is None:
        return []
    frozen = str(not train_backbone).lower()
    return [f"--policy.freeze_vision_encoder={frozen}", f"--policy.train_expert_only={frozen}"]


def eval_args(req: FinetuneRequest) -> list[str]:
    """lerobot-train's periodic evaluation in our sim (`--env.type=so100_tabletop`)."""
    if not req.eval_freq:
        return []
    return [
        f"--env.type={ENV_TYPE}",
        f"--env.task={req.eval_task}",
        f"--env_eval_freq={req.eval_freq}",
        f"--eval.n_episodes={req.eval_episodes}",
        "--eval.batch_size=1",
        f"--seed={req.eval_seed}",
    ]


__all__ = ["FinetuneRequest", "backbone_args", "eval_args"]
