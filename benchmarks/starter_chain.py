"""The shipped starter's training chain: a `pick_place` starter taught `stack(red,blue)` from its
own states (DAgger), then both tasks together with its VLM unfrozen.

Every stage is the CLI a user runs (`demos`, `finetune`), in a subprocess, skipped when its
output exists in `--work` (so a run resumes where it stopped, or after a crash); a stage's
demos are generated as two halves, one per core (`taskset`), and merged by the finetune.
The stages, in order (`STAGES`; each finetune starts from the stage before):

1. `pick_place` demos of every colour (the first starter's 150: 30 from home and 20 from
   recovery starts per colour, `benchmarks/learning_starter.py`'s seeds);
2. `s0`: `--base` (the first starter, `pick_place` only) on 120 `stack(red,blue)` demos;
3. `r1`..`r3`: DAgger rounds: 60 `demos --start policy` of `stack(red,blue)` (the policy of the
   stage before drives for a random handover time, the expert records the rest), then a
   finetune on every stack demo so far;
4. `r4`: 60 more DAgger demos from `r3` (its weights are not trained further: a fourth round
   of the same recipe fell back, benchmarks/README.md "thirteenth session");
5. `both`: `r3` on the `pick_place` demos and every stack demo, VLM frozen;
6. `seeing`: `both` on the same demos with its VLM trained too (`finetune --train-backbone`);
7. `r5`: 60 DAgger demos from `seeing`, then `seeing` on everything;
8. `f1`, `f2`: two DAgger rounds whose expert descends at once when the cube it carries is
   near above its goal (`ExpertConfig.descend_tol`, fifteenth session), each policy driving
   at the shipped card's settings; each round trains on the `pick_place` demos, the 120 stack
   demos from home and these rounds' demos only: the earlier rounds' labels ("move over the
   goal, stop, then descend") kept the policy hovering;
9. `k1`, `k2`: two more DAgger rounds, whose expert carries a stacked cube with the wrist's
   yaw kept instead of turning it to the bottom cube's (`ExpertConfig.align_stack_yaw`,
   sixteenth session), with 120 new stack demos from home (`keep`, the seeds of `stack`); the
   second half of each round hands over late (4-10 s), where the policy hovers; each trains on
   the `pick_place` demos and these demos only (every earlier stack demo turns the cube).

The stages before `f1` were recorded by the expert before its descend rule, and those before
`keep` by one that turned a stacked cube (a rebuild records them all with today's expert, so
its `stack` and `keep` are the same demos; the chain's checkpoints before `f1` drive their
DAgger rounds without a card, at `demos`' defaults, as the shipped runs did). The last
stage's last checkpoint is the starter (`policy/smolvla/starter_model`, after its card is
written from `eval`s). Stage wall times are written to `WORK/times.json`. About 4.6 h of this
2-core machine from the first starter (an AVX-512 EPYC; earlier VMs were 2x slower).

    .venv/bin/python benchmarks/starter_chain.py --base FIRST_STARTER --work benchmarks/out/chain
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "app.cli.main"]
STACK = "stack(red,blue)"


@dataclass(frozen=True)
class Demos:
    """`episodes` demos of `task` as two halves (`name`_a, `name`_b from `seed`, `seed` +
    `half_step`), from `start`; with `start="policy"`, the stage `policy` drives for
    `handover` s (the second half for `late` s where given), at the shipped card's settings
    with `card`, else at `demos`' defaults."""

    name: str
    task: str
    episodes: int
    seed: int
    start: str = "home"
    policy: str | None = None
    handover: tuple[float, float] = (1.0, 8.0)
    halves: bool = True
    half_step: int = 500
    card: bool = False
    late: tuple[float, float] | None = None


@dataclass(frozen=True)
class Train:
    """A finetune of stage `base` (or `--base`) on the datasets of `data` stages."""

    name: str
    base: str | None
    data: tuple[str, ...]
    steps: int
    lr: float
    train_backbone: bool = False


COLOURS = {"red": 0, "green": 100, "blue": 300}  # learning_starter.py's first seeds
PICK = tuple(
    Demos(f"{kind}_{c}", f"pick_place({c})", n, seed + off, start, halves=False)
    for c, seed in COLOURS.items()
    for kind, n, off, start in (("pp", 30, 0, "home"), ("rec", 20, 2000, "recovery"))
)
STACK_DATA = ("stack", "dag1", "dag2", "dag3", "dag4")
PICK_DATA = tuple(d.name for d in PICK)
STAGES: tuple[Demos | Train, ...] = (
    *PICK,
    Demos("stack", STACK, 120, 4000),
    Train("s0", None, ("stack",), 6000, 5e-4),
    Demos("dag1", STACK, 60, 10000, "policy", "s0", (0.5, 4.0)),
    Train("r1", "s0", STACK_DATA[:2], 4000, 5e-4),
    Demos("dag2", STACK, 60, 12000, "policy", "r1"),
    Train("r2", "r1", STACK_DATA[:3], 4000, 5e-4),
    Demos("dag3", STACK, 60, 14000, "policy", "r2"),
    Train("r3", "r2", STACK_DATA[:4], 4000, 5e-4),
    Demos("dag4", STACK, 60, 16000, "policy", "r3"),
    Train("both", "r3", (*PICK_DATA, *STACK_DATA), 4000, 3e-4),
    Train("seeing", "both", (*PICK_DATA, *STACK_DATA), 3000, 3e-4, True),
    Demos("dag5", STACK, 60, 11000, "policy", "seeing"),
    Train("r5", "seeing", (*PICK_DATA, *STACK_DATA, "dag5"), 3000, 3e-4),
    Demos("fun1", STACK, 60, 20000, "policy", "r5", half_step=100, card=True),
    Train("f1", "r5", (*PICK_DATA, "stack", "fun1"), 3000, 3e-4),
    Demos("fun2", STACK, 60, 20200, "policy", "f1", half_step=100, card=True),
    Train("f2", "f1", (*PICK_DATA, "stack", "fun1", "fun2"), 3000, 3e-4),
    Demos("keep", STACK, 120, 4000),
    Demos("kf1", STACK, 60, 21000, "policy", "f2", half_step=100, card=True, late=(4.0, 10.0)),
    Train("k1", "f2", (*PICK_DATA, "keep", "kf1"), 3000, 3e-4),
    Demos("kf2", STACK, 60, 21200, "policy", "k1", half_step=100, card=True, late=(4.0, 10.0)),
    Train("k2", "k1", (*PICK_DATA, "keep", "kf1", "kf2"), 3000, 3e-4),
)
SHIPPED_CARD = ROOT / "policy" / "smolvla" / "starter_model" / "card.json"


def model(work: Path, stage: str) -> Path:
    return work / stage / "checkpoints" / "last" / "pretrained_model"


def datasets(work: Path, demos: Demos) -> list[Path]:
    names = [f"{demos.name}_a", f"{demos.name}_b"] if demos.halves else [demos.name]
    return [work / "data" / n for n in names]


def run_all(cmds: list[list[str]], log: Path) -> None:
    """Run `cmds` at once, the i-th pinned to core i with one torch thread; stderr to `log`."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1",
           "HF_DATASETS_OFFLINE": "1"}  # fmt: skip
    with log.open("a") as f:
        procs = []
        for core, cmd in enumerate(cmds):
            f.write("$ " + " ".join(cmd) + "\n")
            f.flush()
            procs.append(subprocess.Popen(["taskset", "-c", str(core), *cmd], cwd=ROOT,
                                          env=env, stdout=f, stderr=f))  # fmt: skip
        failed = [c for c, p in zip(cmds, procs, strict=True) if p.wait() != 0]
    if failed:
        raise SystemExit(f"{' '.join(failed[0])} failed; see {log}")


def demos_cmds(work: Path, stage: Demos, base: str) -> list[list[str]]:
    outs = datasets(work, stage)
    n = stage.episodes // len(outs)
    cmds = []
    for i, out in enumerate(outs):
        if out.exists():
            continue  # a half written before (the demos CLI refuses an existing --out)
        seed = str(stage.seed + stage.half_step * i)
        cmd = [*CLI, "demos", "--task", stage.task, "--episodes", str(n), "--seed", seed,
               "--start", stage.start, "--out", str(out), "--json"]  # fmt: skip
        if stage.start == "policy":
            policy = str(model(work, stage.policy)) if stage.policy else base
            if stage.card:
                give_card(Path(policy))
            handover = stage.late if stage.late and i == 1 else stage.handover
            cmd += ["--policy", policy, "--handover", *(f"{h:g}" for h in handover)]
        cmds.append(cmd)
    return cmds


def give_card(ckpt: Path) -> None:
    """Write the shipped starter's async and sampling settings as `ckpt`'s card (if it has
    none), so that `demos --start policy` drives it at them."""
    card = ckpt / "card.json"
    if not card.is_file():
        shipped = json.loads(SHIPPED_CARD.read_text())
        card.write_text(json.dumps({k: shipped[k] for k in ("async", "sampling")}, indent=1))


def train_cmd(work: Path, stage: Train, base: str) -> list[str]:
    data = [d for s in STAGES if isinstance(s, Demos) and s.name in stage.data
            for d in datasets(work, s)]  # fmt: skip
    policy = str(model(work, stage.base)) if stage.base else base
    cmd = [*CLI, "finetune", *(a for d in data for a in ("--dataset", str(d))), "--policy",
           policy, "--steps", str(stage.steps), "--lr", f"{stage.lr:g}", "--save-freq", "1000",
           "--out", str(work / stage.name), "--device", "cpu"]  # fmt: skip
    return cmd + (["--train-backbone"] if stage.train_backbone else [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--base",
        required=True,
        help="the first starter (pick_place only): learning_starter.py's second stage, or the "
        "files of git show 44c703c:policy/smolvla/starter_model",
    )
    ap.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "out" / "chain")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    log, times_file = args.work / "log.txt", args.work / "times.json"
    times = json.loads(times_file.read_text()) if times_file.is_file() else {}
    # the pick_place demos need no policy: run them two at a time
    pick = [c for s in PICK for c in demos_cmds(args.work, s, args.base)]
    for stage in tqdm(STAGES, desc="starter chain", unit="stage"):
        t0 = time.monotonic()
        if isinstance(stage, Demos):
            if stage in PICK:
                cmds, pick = pick[:2], pick[2:]
            else:
                cmds = demos_cmds(args.work, stage, args.base)
        else:
            done = model(args.work, stage.name).is_dir()
            cmds = [] if done else [train_cmd(args.work, stage, args.base)]
        if cmds:
            run_all(cmds, log)
            times[stage.name] = times.get(stage.name, 0.0) + time.monotonic() - t0
            times_file.write_text(json.dumps(times, indent=1))
    print(f"the starter: {model(args.work, STAGES[-1].name)}")


if __name__ == "__main__":
    main()
