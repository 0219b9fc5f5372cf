"""The finetune panel: pick datasets and a base, train in the background, watch progress,
then hot-swap the new checkpoint into the running app, see a quick success rate, blend it with
the starter (`app.ui.panels.blend`) and check it open loop on recorded frames
(`app.ui.panels.diagnose`).

Self-contained: `FinetunePanel(server, runtime, data_dir, notify, gate, inference)`.
Training is a `policy.train.job.FinetuneJob` (a `lerobot-train` subprocess), polled at 2 Hz on
a daemon thread; loading a policy and the quick evaluation run on their own threads, so no
GUI callback blocks. The browser only sends dropdown choices and checkbox states, never a
path: labels map to server-side paths in `app.runtime.catalog`. Every input is checked by the
inbound filter (teacher only, numbers within `app.limits`) and read back through `Gate.read`;
Start finetune and Quick evaluation are rate limited per browser. Names, tasks and log lines are
escaped before they enter markdown; the loss plot is sent only when new points arrived,
decimated to `LOSS_PLOT_POINTS`. Errors go to `notify(level, text)` and to the log.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np
import viser
import viser.uplot

from app.classroom.checks import finite_in
from app.classroom.gate import EVERYONE, Gate
from app.classroom.roles import Right
from app.limits import BATCH_SIZE_MAX, EVAL_EPISODES_MAX, FINETUNE_STEPS_MAX, LOSS_PLOT_POINTS
from app.runtime.catalog import (
    RUNS_DIR,
    find_checkpoints,
    find_pretrained,
    policy_choices,
    quick_eval,
    task_for_instruction,
)
from app.runtime.policies import load_policy
from app.runtime.policy_runtime import PolicyRuntime
from app.ui.panels.blend import BlendView
from app.ui.panels.diagnose import DiagnoseView
from app.ui.text import md_escape
from policy.net import hub_offline
from policy.train.recipe import FEW_SHOT as RECIPE
from policy.train.recipe import Recipe, recipe_for

if TYPE_CHECKING:
    from policy.train.job import FinetuneJob, FinetuneProgress

log = logging.getLogger(__name__)

PANEL_EVAL_EPISODES: Final = 3  # seeded sim episodes per in-training evaluation

TINY: Final = "tiny (offline, from scratch)"
STARTER: Final = "starter (SmolVLA trained here)"
HUB_BASE: Final = "lerobot/smolvla_base"
POLL_S: Final = 0.5  # [s] between progress refreshes


def hub_online() -> bool:
    """True unless HF_HUB_OFFLINE is set (no network probe: the classroom is offline)."""
    return not hub_offline()


class FinetunePanel:
    """GUI for finetuning and choosing policies; see the module docstring."""

    def __init__(
        self,
        server: viser.ViserServer,
        runtime: PolicyRuntime,
        data_dir: str | Path,
        notify: Callable[[str, str], None],
        gate: Gate | None = None,
        inference: str = "fast",
    ) -> None:
        """`notify(level, text)` with level info | warning | error. `inference`: the SmolVLA
        path the app serves (`app.runtime.policies.load_policy`), used by "Use this policy" and
        Quick evaluation. The lists refresh themselves when a run finishes; call `refresh()`
        when datasets change elsewhere."""
        self.server, self.runtime, self.data_dir = server, runtime, Path(data_dir)
        self.gate = gate or Gate.open(server)  # finetunes and policy swaps: teacher only
        self._notify, self.inference = notify, inference
        self._refresh_lock = threading.Lock()  # the button, the record panel and a finished run
        self.job: FinetuneJob | None = None
        self._task_text = ""  # the instruction of the last finetune's first dataset
        self._ds_boxes: dict[str, viser.GuiCheckboxHandle] = {}
        self._ds_tasks: dict[str, tuple[str, ...]] = {}
        self._bases: dict[str, str] = {}
        self._policies: dict[str, str] = {}
        self._busy = threading.Lock()  # one load / eval at a time
        self._loss_sent: tuple[int, int] = (-1, -1)  # (loss, success) points sent
        self._build()
        self.refresh()

    # ---- GUI ----------------------------------------------------------------------------
    def _build(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Finetune"):
            self._ds_folder = gui.add_folder("Datasets")
            self.base = gui.add_dropdown("Base", (STARTER,))  # few-shot: the loop that works
            self.steps = gui.add_number(
                "Steps", RECIPE.steps, min=1, max=FINETUNE_STEPS_MAX, step=1
            )
            self.batch = gui.add_number(
                "Batch size", RECIPE.batch_size, min=1, max=BATCH_SIZE_MAX, step=1
            )
            self.eval_every = gui.add_number(
                "Sim eval every", RECIPE.steps // 3, min=0, max=FINETUNE_STEPS_MAX, step=1,
                hint="Steps between in-sim evaluations while training (0: none)",
            )  # fmt: skip
            self.expected = gui.add_markdown(self._expected_text(RECIPE.steps, RECIPE.batch_size))
            self.start_button = gui.add_button("Start finetune", color="green")
            self.cancel_button = gui.add_button("Cancel", color="red", disabled=True)
            self.refresh_button = gui.add_button("Refresh lists")
            self.bar = gui.add_progress_bar(0.0)
            self.status = gui.add_markdown("No finetune yet.")
            self.plot = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.full(1, np.nan)),
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="loss", stroke="#e8641a", width=2),
                    viser.uplot.Series(
                        label="sim success [%]", stroke="#2a9d3a", width=2, scale="pct",
                        points={"show": True, "size": 7}, spanGaps=True,
                    ),
                ),
                scales={
                    "x": viser.uplot.Scale(time=False, auto=True),
                    "pct": viser.uplot.Scale(auto=False, range=(0.0, 100.0)),
                },
                title="training loss and in-sim success",
                aspect=2.0,
            )  # fmt: skip
            with gui.add_folder("Log", expand_by_default=False):
                self.log_tail = gui.add_markdown("")
        with gui.add_folder("Policy"):
            self.policy = gui.add_dropdown("Policy", ("scripted (expert)",))
            self.use_button = gui.add_button("Use this policy")
            self.eval_episodes = gui.add_number(
                "Eval episodes", 5, min=1, max=EVAL_EPISODES_MAX, step=1
            )
            self.eval_button = gui.add_button("Quick evaluation")
            self.eval_result = gui.add_markdown("")
            with gui.add_folder("Blend with the starter", expand_by_default=False):
                self.blend = BlendView(
                    self.server, self.gate, self._notify, self.data_dir, self._chosen,
                    lambda run: self.refresh(select=self._run_label(run)),
                )  # fmt: skip
            with gui.add_folder("Open-loop check", expand_by_default=False):
                self.diagnose = DiagnoseView(
                    self.server, self.gate, self._notify, self.runtime.model, self._chosen
                )
        teach, gate = Right.TEACH, self.gate
        for handle in (self.policy, self.eval_episodes, self.eval_every):
            gate.value(handle, teach)
        gate.value(self.base, teach, lambda _: self._base_changed())
        for handle in (self.steps, self.batch):  # the expected time follows the settings
            gate.value(handle, teach, lambda _: self._update_expected())
        gate.button(self.start_button, teach, lambda _: self._start(), action="finetune")
        gate.button(self.cancel_button, teach, lambda _: self._cancel())
        gate.button(self.refresh_button, EVERYONE, lambda _: self.refresh(), action="refresh")
        gate.button(
            self.use_button, teach, lambda _: self._background(self._use, gate.read(self.policy))
        )
        gate.button(
            self.eval_button,
            teach,
            lambda _: self._background(self._eval, gate.read(self.policy)),
            action="quick_eval",
        )

    def refresh(self, select: str | None = None) -> None:
        """Re-read the datasets, bases and policies under the data dir (any thread)."""
        with self._refresh_lock:
            self._refresh(select)

    def _refresh(self, select: str | None) -> None:
        from policy.data.store import list_datasets

        ticked = {name: self.gate.read(box) for name, box in self._ds_boxes.items()}
        for box in self._ds_boxes.values():
            box.remove()
        self._ds_boxes.clear()
        datasets = [d for d in list_datasets(self.data_dir) if d.episodes > 0]
        with self._ds_folder:
            for d in datasets:
                label = f"{d.name} ({d.episodes} ep)"
                value = ticked.get(d.name, len(datasets) == 1)
                box = self.server.gui.add_checkbox(label, value)
                self.gate.value(box, Right.TEACH)
                self._ds_boxes[d.name] = box
                self._ds_tasks[d.name] = d.tasks
        self.diagnose.set_datasets(
            {f"{d.name} ({d.episodes} ep)": self.data_dir / d.name for d in datasets}
        )
        runs = {f"checkpoint: {k}": str(v) for k, v in find_checkpoints(self.data_dir).items()}
        pre = {f"pretrained: {k}": str(v) for k, v in find_pretrained(self.data_dir).items()}
        hub = {HUB_BASE: HUB_BASE} if hub_online() else {}
        self._bases = {STARTER: "starter", TINY: "tiny", **pre, **runs, **hub}
        self.base.options = tuple(self._bases)
        self._policies = policy_choices(self.data_dir)
        current = self.gate.read(self.policy)
        self.policy.options = tuple(self._policies)
        if select in self._policies:
            self.policy.value = select
        elif current in self._policies:
            self.policy.value = current

    # ---- finetune -----------------------------------------------------------------------
    def _selected(self) -> list[str]:
        return [name for name, box in self._ds_boxes.items() if self.gate.read(box) is True]

    def datasets_in_use(self, name: str) -> str | None:
        """Why dataset `name` may not be trashed now (a finetune on it runs), else None."""
        job = self.job
        if job is None or job.progress().finished:
            return None
        used = {p.name for p in job.request.datasets}
        return "a finetune trains on it" if name in used else None

    def _start(self) -> None:
        from policy.train.job import FinetuneJob, FinetuneRequest

        names = self._selected()
        if not names:
            self._notify("warning", "Tick at least one dataset with episodes to finetune on.")
            return
        base_label = self.gate.read(self.base)
        base = self._bases.get(base_label)
        if base is None:
            self._notify("error", f"unknown base {base_label!r}; press Refresh lists")
            return
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = self.data_dir / RUNS_DIR / f"{stamp}-{'-'.join(names)[:40]}"
        try:
            request = FinetuneRequest(
                datasets=tuple(self.data_dir / n for n in names),
                policy=base,
                steps=int(finite_in(self.gate.read(self.steps), 1, FINETUNE_STEPS_MAX)),
                batch_size=int(finite_in(self.gate.read(self.batch), 1, BATCH_SIZE_MAX)),
                out_dir=out,
                **self._eval_settings(names[0]),
            )
            job = FinetuneJob(request)
            job.start()
        except Exception as e:  # mismatch, no episodes, busy: shown, not swallowed
            log.warning("finetune refused: %s", e)
            self._notify("error", f"Finetune not started: {e}")
            return
        self.job, self._task_text = job, self._ds_tasks.get(names[0], ("",))[0]
        self._loss_sent: tuple[int, int] = (-1, -1)
        self.start_button.disabled, self.cancel_button.disabled = True, False
        norm = "the base's" if request.resolved_norm_stats == "base" else "the demos'"
        lr = "the base's lr" if request.resolved_lr is None else f"lr {request.resolved_lr:g}"
        self._notify(
            "info",
            f"Finetune started: {len(names)} dataset(s), {request.steps} steps, {lr}, "
            f"normalised with {norm} stats",
        )
        threading.Thread(
            target=self._watch, args=(job,), name="finetune-watch", daemon=True
        ).start()

    def _recipe(self) -> Recipe:
        """The recipe of the chosen base (`policy.train.recipe.recipe_for`)."""
        return recipe_for(self._bases.get(str(self.gate.read(self.base)), "starter"))

    def _base_changed(self) -> None:
        """A new base brings its recipe's steps and batch size (and so the expected time)."""
        recipe = self._recipe()
        self.steps.value, self.batch.value = recipe.steps, recipe.batch_size
        self.eval_every.value = recipe.steps // 3
        self._update_expected()

    def _expected_text(self, steps: int, batch: int, recipe: Recipe = RECIPE) -> str:
        minutes = recipe.expected_wall_s(steps, batch) / 60
        return f"expected: about {minutes:.0f} min on a quiet 2-core CPU (plus sim evaluations)"

    def _update_expected(self) -> None:
        try:
            steps = int(finite_in(self.gate.read(self.steps), 1, FINETUNE_STEPS_MAX))
            batch = int(finite_in(self.gate.read(self.batch), 1, BATCH_SIZE_MAX))
        except ValueError:
            return
        self.expected.content = self._expected_text(steps, batch, self._recipe())

    def _eval_settings(self, dataset: str) -> dict[str, object]:
        """In-sim evaluation while training: on the task the first dataset demonstrates."""
        every = int(finite_in(self.gate.read(self.eval_every), 0, FINETUNE_STEPS_MAX))
        task = None
        for text in self._ds_tasks.get(dataset, ()):
            try:
                task = task_for_instruction(text)
                break
            except ValueError:
                continue
        if not every or task is None:
            return {}
        return {"eval_freq": every, "eval_episodes": PANEL_EVAL_EPISODES, "eval_task": task}

    def _cancel(self) -> None:
        if self.job is not None:
            self.cancel_button.disabled = True
            job = self.job
            threading.Thread(target=job.cancel, name="finetune-cancel", daemon=True).start()

    def _watch(self, job: FinetuneJob) -> None:
        while True:
            p = job.progress()
            self._show(p)
            if p.finished:
                break
            time.sleep(POLL_S)
        self.start_button.disabled, self.cancel_button.disabled = False, True
        if p.state == "done":
            label = self._run_label(job.request.out_dir)
            self.refresh(select=label)
            share = job.request.resolved_blend
            mixed = f" ({share:g} of it blended with the starter)" if share < 1 else ""
            self._notify("info", f"Finetune done: {label}{mixed}; running a quick evaluation")
            self._background(self._eval, label)
        elif p.state == "cancelled":
            kept = p.checkpoint or "none saved yet"
            self._notify("warning", f"Finetune cancelled at step {p.step}; kept: {kept}")
            self.refresh()
        else:
            self._notify("error", f"Finetune failed: {p.error}")

    def _show(self, p: FinetuneProgress) -> None:
        self.bar.value = 100.0 * p.step / max(1, p.total)
        eta = f", ETA {p.eta_s:.0f} s" if p.eta_s is not None else ""
        loss = f", loss {p.loss[-1][1]:.4f}" if p.loss else ""
        self.status.content = (
            f"**{p.state}**: step {p.step} / {p.total}{loss}{eta} ({p.elapsed_s:.0f} s)"
        )
        if p.success:
            last_step, rate = p.success[-1]
            self.status.content += f" · sim success {100 * rate:.0f}% at step {last_step}"
        if p.evaluating:
            self.status.content += " · evaluating in the sim..."
        sent = (len(p.loss), len(p.success))
        if p.loss and sent != self._loss_sent:  # only new points are worth sending
            pts = np.asarray(p.loss, float)  # (n, 2) step, loss
            if len(pts) > LOSS_PLOT_POINTS:  # bounded: evenly spaced, first and newest kept
                pts = pts[np.unique(np.linspace(0, len(pts) - 1, LOSS_PLOT_POINTS).astype(int))]
            success = np.full(len(pts), np.nan)  # [%] at the loss point nearest each eval
            for step, rate in p.success:
                success[int(np.argmin(np.abs(pts[:, 0] - step)))] = 100.0 * rate
            self.plot.data = (pts[:, 0].copy(), pts[:, 1].copy(), success)
            self._loss_sent = sent
        tail = "  \n".join(md_escape(line[-160:]) for line in p.log_tail[-12:])
        self.log_tail.content = tail

    # ---- policies -----------------------------------------------------------------------
    def _background(self, fn: Callable[[str], None], label: str) -> None:
        def run() -> None:
            if not self._busy.acquire(blocking=False):
                self._notify("warning", "Busy loading or evaluating a policy; try again soon.")
                return
            try:
                fn(label)
            except Exception as e:  # reported to the UI and the log
                log.exception("policy action failed")
                self._notify("error", f"{type(e).__name__}: {e}")
            finally:
                self._busy.release()

        threading.Thread(target=run, name="finetune-panel", daemon=True).start()

    def _spec(self, label: str) -> str:
        spec = self._policies.get(label)
        if spec is None:
            raise ValueError(f"unknown policy {label!r}; choose one of {list(self._policies)}")
        return spec

    def _run_label(self, run: Path) -> str:
        """The Policy list's label of run dir `run` (`app.runtime.catalog.policy_choices`)."""
        return f"checkpoint: {run.relative_to(self.data_dir)}"

    def _chosen(self) -> tuple[str, str]:
        """The Policy list's choice: (label, `load_policy` spec)."""
        label = str(self.gate.read(self.policy))
        return label, self._spec(label)

    def _use(self, label: str) -> None:
        policy = load_policy(self._spec(label), self.runtime.model, inference=self.inference)
        self.runtime.swap_policy(policy)
        self._notify("info", f"Now running {label}")

    def _eval(self, label: str) -> None:
        spec = self._spec(label)
        text = self._task_text or self._default_instruction()
        n = int(finite_in(self.gate.read(self.eval_episodes), 1, EVAL_EPISODES_MAX))
        name, task = md_escape(label), md_escape(text)
        self.eval_result.content = f"evaluating {name} on '{task}' ({n} episodes)..."

        def step(i: int, ok: bool) -> None:
            self.eval_result.content = (
                f"evaluating {name}: episode {i + 1}/{n} {'✓' if ok else '✗'}"
            )

        try:
            r = quick_eval(spec, text, n, on_episode=step, inference=self.inference)
        except Exception as e:
            self.eval_result.content = f"evaluation of {name} failed: {md_escape(e)}"
            raise
        self.eval_result.content = (
            f"**{name}** on {md_escape(r.task)}: {r.successes}/{r.episodes} successes "
            f"({100 * r.success_rate:.0f} %)"
        )
        self._notify("info", f"{label}: success {r.successes}/{r.episodes} on {r.task}")

    def _default_instruction(self) -> str:
        for tasks in self._ds_tasks.values():
            if tasks:
                return tasks[0]
        raise ValueError("no dataset task to evaluate on; record demos first")


__all__ = ["FinetunePanel", "hub_online"]
