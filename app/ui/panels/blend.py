"""Blend with the starter, under the Policy list: the chosen finetune's weights mixed with the
starter's it was trained from (`policy.smolvla.blend`, WiSE-FT), written as a new run that the
Policy list then offers beside the finetune, to compare with Quick evaluation and to use.

A finetune from the starter is already blended at the few-shot recipe's share (0.75, its
`OUT/blended`); this writes other shares, always from the run's finetune. Measured
(benchmarks/README.md, "Learning, twenty-third session"): 0.75 gives back what a finetune cost a
task the starter already does and keeps the new one; 0.5 keeps more of the starter's other
tasks (`pick_place` 32-41 of 50 after 10 `zone(red)` demos, against 0-5) and less of the new
place (7-12 of 50, against 23-35).

`BlendView(server, gate, notify, data_dir, policy, on_done)` builds its widgets where it is
constructed (the Finetune panel builds it in its Policy folder). The browser sends one number,
the finetune's share (0 = the starter, 1 = the finetune), clamped by the inbound filter and
checked again here; the checkpoint is the server's own Policy-list entry, never a path from the
browser. The blend runs on its own thread (about a second on this CPU), one at a time, rate
limited per browser. It never overwrites a run: the new one is `runs/<finetune>-blend<NN>`
under the data dir, and a second blend at the same share is refused with where the first is.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Final

import viser

from app.classroom.checks import Refused, finite_in
from app.classroom.gate import Gate
from app.classroom.roles import Right
from app.runtime.catalog import RUNS_DIR
from app.ui.panels.one_job import OneJob
from app.ui.text import md_escape
from policy.smolvla.checkpoint import CheckpointError, CheckpointMismatch

log = logging.getLogger(__name__)

CKPT: Final = Path("checkpoints", "last", "pretrained_model")  # a run dir's newest checkpoint
DEFAULT_SHARE: Final = 0.5  # the other share measured: more of the starter's other tasks


def blend_run_dir(data_dir: Path, finetune: Path, share: float) -> Path:
    """Where the blend of run `finetune` at `share` goes: `runs/<name>-blend<NN>` [percent]."""
    return data_dir / RUNS_DIR / f"{finetune.name}-blend{round(100 * share):02d}"


class BlendView:
    """The Blend with the starter widgets and their worker thread; see the module docstring."""

    def __init__(
        self,
        server: viser.ViserServer,
        gate: Gate,
        notify: Callable[[str, str], None],
        data_dir: Path,
        policy: Callable[[], tuple[str, str]],
        on_done: Callable[[Path], None],
    ) -> None:
        """`policy()` is the Policy list's choice as (label, `load_policy` spec), raising
        `ValueError` for an unknown one; `on_done(run_dir)` is called with each new blend."""
        self.server, self.gate, self._notify = server, gate, notify
        self.data_dir, self._policy, self._on_done = Path(data_dir), policy, on_done
        self._job = OneJob("blend")
        gui = server.gui
        self.share = gui.add_slider(
            "Finetune share", min=0.0, max=1.0, step=0.05, initial_value=DEFAULT_SHARE,
            hint="0 = the starter, 1 = the finetune alone; a run from the starter is already "
            "0.75; 0.5 keeps more of the starter's other tasks, less of the new one",
        )  # fmt: skip
        self.button = gui.add_button("Blend with the starter", hint="A new run, no training")
        self.result = gui.add_markdown("")
        gate.value(self.share, Right.TEACH)
        gate.button(self.button, Right.TEACH, lambda _: self.start(), action="blend")

    def start(self) -> bool:
        """Blend the Policy list's choice at the chosen share; False (and the reason shown)
        when it cannot start. The blend itself runs on its own thread."""
        try:
            share = float(finite_in(self.gate.read(self.share), 0.0, 1.0))
            label, spec = self._policy()
        except (ValueError, Refused) as e:
            return self._refuse(str(e))
        finetune = Path(spec)
        if not finetune.is_absolute() or not (finetune / "checkpoints").is_dir():
            return self._refuse(
                f"{label} is not a finetune: choose a checkpoint trained from the starter"
            )
        out = blend_run_dir(self.data_dir, finetune, share)
        if (out / CKPT).exists():
            return self._refuse(f"already blended at this share: choose {out.name} in the list")

        def first() -> None:
            self.result.content = f"blending {md_escape(label)} ..."

        if not self._job.start(self._run, label, finetune, share, out, first=first):
            return self._refuse("A blend is being written; wait for it to finish.")
        return True

    def wait(self, timeout_s: float) -> bool:
        """Block until no blend runs (tests, shutdown); False on timeout."""
        return self._job.wait(timeout_s)

    def _refuse(self, text: str) -> bool:
        self.result.content = f"**Not blended:** {md_escape(text)}"
        self._notify("warning", f"Blend: {text}")
        return False

    def _run(self, label: str, finetune: Path, share: float, out: Path) -> None:
        from policy.smolvla.blend import blend_checkpoints
        from policy.smolvla.starter import starter_checkpoint

        try:
            blend_checkpoints(starter_checkpoint(), finetune, share, out / CKPT)
            self.result.content = (
                f"**{md_escape(out.name)}**: {share:.2f} of {md_escape(label)}, "
                f"{1 - share:.2f} of the starter. Quick-evaluate both before you use one."
            )
            self._notify("info", f"Blend written: {out.name}")
            self._on_done(out)
        except (CheckpointError, CheckpointMismatch) as e:  # not a finetune of the starter
            self.result.content = f"**Not blended:** {md_escape(e)}"
            self._notify("warning", f"Blend: {e}")
        except Exception as e:  # shown, logged; the app runs on
            log.exception("blend of %s failed", label)
            self.result.content = f"**The blend failed:** {md_escape(f'{type(e).__name__}: {e}')}"
            self._notify("error", f"Blend of {label} failed: {type(e).__name__}: {e}")
        finally:
            if not (out / CKPT).exists():  # nothing half-written is left to refuse the next try
                shutil.rmtree(out, ignore_errors=True)


__all__ = ["DEFAULT_SHARE", "BlendView", "blend_run_dir"]
