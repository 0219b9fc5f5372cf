"""The training recipes `finetune` and the Finetune panel start from: what was measured to make
a SmolVLA trained here succeed in our sim (benchmarks/README.md, "Learning"). Both default to
`FEW_SHOT` from the shipped starter, the loop that succeeds on held-out layouts; `DEFAULT` is
`tiny` from scratch's.

`DEFAULT` was measured on one demonstration of `pick_place` (seed 0), tiny SmolVLA from
scratch, batch 8, scored by `eval` on that layout: at lerobot's default lr 1e-4 the policy did
not reproduce it after 1000 steps (0/1; the gripper stopped 1.8 cm short of the cube), at lr
1e-3 it did after 750 and 1500 steps (1/1), with lerobot's default freezing (only the action
expert and the projections train) as with the whole backbone unfrozen, which made no difference
there. So the recipe changes the learning rate only. Checkpoints keep it in their config, so a
finetune from one inherits it. From scratch on 10 demos (varied layouts) no setting tried here
succeeded on held-out layouts; from the starter, `FEW_SHOT` does (below).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final


@dataclass(frozen=True)
class Recipe:
    """Settings of a from-scratch run; times [s] measured on one core of this 2-core VM."""

    steps: int = 1500
    batch_size: int = 8
    lr: float = 1e-3  # AdamW; lerobot's cosine schedule with warm-up shrinks to fit `steps`
    train_backbone: bool = False  # True: unfreeze SigLIP and the SmolLM layers too
    step_s: float = 0.14  # [s] per step at batch 8, tiny, quiet host (about 7 steps/s)
    #: The finetune's share of the weights of the run's policy, blended with a checkpoint
    #: base's (WiSE-FT, `policy.smolvla.blend`) into `OUT/blended`; 1 = lerobot-train's own.
    blend: float = 1.0
    startup_s: float = 20.0  # [s] lerobot-train's start-up before the first step

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or not self.lr > 0 or not 0 < self.blend <= 1:
            raise ValueError(f"bad recipe {self}")

    def policy_args(self) -> list[str]:
        """The `--policy.*` arguments of `lerobot-train` for a from-scratch base."""
        out = [f"--policy.optimizer_lr={self.lr:g}"]
        if self.train_backbone:
            out += ["--policy.freeze_vision_encoder=false", "--policy.train_expert_only=false"]
        return out

    def expected_wall_s(self, steps: int, batch_size: int) -> float:
        """A rough wall time [s] for `steps` at `batch_size` on this kind of machine (a busy
        host is 2-5x slower); shown before a run starts."""
        return self.startup_s + steps * self.step_s * max(1.0, batch_size / self.batch_size)


DEFAULT: Final = Recipe()
#: `small` from scratch: the whole backbone trains (frozen, its random vision features would
#: never learn where a cube is). Not yet a recipe that succeeds: on 30 demos of each colour it
#: scored 0 of 30 held-out layouts (benchmarks/README.md, "Learning, fourth session").
SMALL: Final = Recipe(steps=6000, train_backbone=True, step_s=0.30)
#: A `small` base written by `smolvla-playground pretrain` (vision and language pretrained):
#: lerobot-train keeps the base's own settings (lr 1e-3, vision encoder frozen); this gives the
#: steps and batch size the Finetune panel starts from and the time it expects.
PRETRAINED: Final = Recipe(steps=6000, step_s=0.33)
#: Few-shot from the shipped starter (`finetune --policy starter`): 1500 steps at lr 1e-4 (its
#: config's own 3e-4, what it was trained at, is passed over: `FinetuneRequest.resolved_lr`),
#: the VLM trained too (`--no-train-backbone` freezes it), the starter's normalisation stats
#: kept (`policy.train.norm`), and the last checkpoint blended with the starter, 0.75 of the
#: finetune's weights (`policy.smolvla.blend`, into `OUT/blended`): about 9 minutes of one quiet
#: core. On 10 demos of `zone(red)`, a place the starter was never shown, it took held-out
#: success from 0 to 46% (the finetune alone 46%; lr 3e-4: 20%); on 10 new demos of
#: `pick_place`, a task it does, it keeps the starter's 80% (the finetune alone 62%; lr 3e-4:
#: 48%), and on `stack` 50% of its 56% (the finetune alone 36%) (benchmarks/README.md,
#: "twentieth" and "twenty-third session"). Measured against the finetune alone: lr 3e-5
#: (`pick_place` 66%, `zone(red)` 36%) and a 375-step run (`pick_place` 64%, `zone(red)` 34%;
#: "twenty-first session"); 30-step chunks (the same within the noise over four demo sets),
#: lerobot's image augmentation (`zone(red)` 32%) and 40 replayed expert demos (`pick_place`
#: 62%, `zone(red)` 60%; "twenty-second session", `benchmarks/fewshot_levers.py`); a blend at
#: 0.5 (`pick_place` 74%, `zone(red)` 24%; "twenty-third session").
FEW_SHOT: Final = Recipe(steps=1500, lr=1e-4, step_s=0.33, blend=0.75)
RECIPES: Final = {"tiny": DEFAULT, "small": SMALL, "starter": FEW_SHOT}


def is_pretrain_base(base: str) -> bool:
    """Is `base` a `pretrained_model` dir written by `smolvla-playground pretrain` (its parent
    holds `pretrain.json`), or that output dir itself?"""
    path = Path(base)
    return (path.parent / "pretrain.json").is_file() or (
        (path / "pretrain.json").is_file() and (path / "pretrained_model").is_dir()
    )


def recipe_for(base: str) -> Recipe:
    """The recipe of a from-scratch base (`tiny`, `small`), of the shipped `starter` or of a
    `pretrain` output (`PRETRAINED`); a checkpoint or Hub base keeps the settings it was
    trained with (so do the starter and a `pretrain` base), and gets the recipe's steps and
    batch size (`DEFAULT`'s for any other checkpoint PATH or Hub id)."""
    if base in RECIPES:
        return RECIPES[base]
    return PRETRAINED if is_pretrain_base(base) else DEFAULT


__all__ = [
    "DEFAULT",
    "FEW_SHOT",
    "PRETRAINED",
    "RECIPES",
    "SMALL",
    "Recipe",
    "is_pretrain_base",
    "recipe_for",
]
