"""The open-loop check under the Policy list: the chosen policy on a recorded dataset's frames,
its predicted actions against the recorded ones, one joint at a time (uPlot), and the
normalised error per joint (0 = perfect, about 1 = no better than the dataset's mean action).
The first thing to look at when a trained policy fails in the sim: units, camera mapping,
normalisation, an off-by-one between state and action.

`DiagnoseView(server, gate, notify, model, policy, inference)` builds its widgets where it is
constructed (the Finetune panel builds it in its Policy folder) and is handed the datasets with
`set_datasets`. A check runs `policy.train.diagnose.open_loop` on its own thread with its own
copy of the policy (`load`, by default `app.runtime.policies.load_policy` on lerobot's stock
path), so the running policy, its queue and the control tick are never touched; one check at a
time, rate limited per browser. The browser sends a dataset label, a joint name and a number of
steps ahead; each is checked against the server's own lists and `app.limits` before use, and
names are escaped before they enter markdown. Actions are in SO-100 units (joints [deg],
gripper [0..100]).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import viser
import viser.uplot

from app.classroom.checks import Refused, finite_in
from app.classroom.gate import Gate
from app.classroom.roles import Right
from app.errors import CliError
from app.limits import DIAGNOSE_FRAMES, DIAGNOSE_HORIZON_MAX
from app.runtime.policies import load_policy
from app.ui.panels.one_job import OneJob
from app.ui.text import md_escape
from policy.features import FEATURE_NAMES
from policy.train.diagnose import DiagnoseError, OpenLoop, open_loop
from policy.types import Policy

log = logging.getLogger(__name__)

NO_DATASET = "(no dataset yet: record or generate demos)"
STRIDE = 5  # every 5th recorded frame (30 Hz frames: 6 checks a second of demonstration)


def _stock_loader(model: mujoco.MjModel) -> Callable[[str], Policy]:
    """`spec -> Policy` on lerobot's stock path: the reference the fast path is checked against,
    with no warm-up thread to wait for."""
    return lambda spec: load_policy(spec, model, inference="stock")


def result_markdown(label: str, dataset: str, r: OpenLoop) -> str:
    """The summary line and the per-joint error table (markdown, names escaped)."""
    rows = "\n".join(
        f"| {name} | {err:.2f} |" for name, err in zip(FEATURE_NAMES, r.joint_error, strict=True)
    )
    return (
        f"**{md_escape(label)}** on {md_escape(dataset)}, {r.horizon} steps ahead: normalised "
        f"error **{r.error:.2f}** over {len(r.frame)} frames (0 = perfect, ~1 = the mean)\n\n"
        f"| joint | error |\n|---|---|\n{rows}"
    )


class DiagnoseView:
    """The Open-loop check widgets and their worker thread; see the module docstring."""

    def __init__(
        self,
        server: viser.ViserServer,
        gate: Gate,
        notify: Callable[[str, str], None],
        model: mujoco.MjModel,
        policy: Callable[[], tuple[str, str]],
        load: Callable[[str], Policy] | None = None,
    ) -> None:
        """`policy()` is the Policy list's choice as (label, `load_policy` spec), raising
        `ValueError` for an unknown one; `load(spec)` builds the copy a check runs (default:
        `load_policy` on the stock path)."""
        self.server, self.gate, self._notify = server, gate, notify
        self._policy, self._load = policy, load or _stock_loader(model)
        self._datasets: dict[str, Path] = {}
        self._job = OneJob("open-loop-check")
        self._last: OpenLoop | None = None
        self._build()

    def _build(self) -> None:
        gui, gate, teach = self.server.gui, self.gate, Right.TEACH
        self.dataset = gui.add_dropdown("Check on", (NO_DATASET,), hint="A recorded dataset")
        self.horizon = gui.add_number(
            "Steps ahead", 0, min=0, max=DIAGNOSE_HORIZON_MAX, step=1,
            hint="Compare action K of each chunk with the action recorded K frames later "
            "(0: units and mapping; 15-30: does the chunk know where the cube is?)",
        )  # fmt: skip
        self.button = gui.add_button("Open-loop check", hint="Predicted against recorded")
        self.bar = gui.add_progress_bar(0.0)
        self.result = gui.add_markdown("")
        self.joint = gui.add_dropdown("Joint", FEATURE_NAMES, initial_value=FEATURE_NAMES[0])
        self.plot = gui.add_uplot(
            data=(np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)),
            series=(
                viser.uplot.Series(label="checked frame"),
                viser.uplot.Series(label="recorded", stroke="#212529", width=2),
                viser.uplot.Series(label="predicted", stroke="#e8641a", width=2),
            ),
            scales={"x": viser.uplot.Scale(time=False, auto=True)},
            title="predicted against recorded",
            aspect=2.0,
        )
        for handle in (self.dataset, self.horizon):
            gate.value(handle, teach)
        gate.value(self.joint, None, lambda _: self._draw())  # looking is everyone's
        gate.button(self.button, teach, lambda _: self.start(), action="diagnose")

    def set_datasets(self, datasets: dict[str, Path]) -> None:
        """Dropdown label -> dataset dir (any thread); the current choice is kept if it stays."""
        current = self.gate.read(self.dataset)
        self._datasets = dict(datasets)
        self.dataset.options = tuple(self._datasets) or (NO_DATASET,)
        if current in self._datasets:
            self.dataset.value = current

    def start(self) -> bool:
        """Start a check of the Policy list's choice on the chosen dataset; False (and the
        reason shown) when it cannot start. The check itself runs on its own thread."""
        label = self.gate.read(self.dataset)
        root = self._datasets.get(label)
        if root is None:
            return self._refuse("Record or generate demos first, then choose a dataset.")
        try:
            horizon = int(
                finite_in(self.gate.read(self.horizon), 0, DIAGNOSE_HORIZON_MAX, integer=True)
            )
            policy_label, spec = self._policy()
        except (ValueError, Refused) as e:
            return self._refuse(str(e))

        def first() -> None:
            self.bar.value = 0.0
            self.result.content = f"loading {md_escape(policy_label)} ..."

        if not self._job.start(self._run, policy_label, spec, root, horizon, first=first):
            return self._refuse("An open-loop check is running; wait for it to finish.")
        return True

    def wait(self, timeout_s: float) -> bool:
        """Block until no check runs (tests, shutdown); False on timeout."""
        return self._job.wait(timeout_s)

    def _refuse(self, text: str) -> bool:
        self.result.content = f"**Not checked:** {md_escape(text)}"
        self._notify("warning", f"Open-loop check: {text}")
        return False

    def _run(self, label: str, spec: str, root: Path, horizon: int) -> None:
        try:
            self._check(label, spec, root, horizon)
        except (DiagnoseError, CliError) as e:  # the dataset or the checkpoint: the user's to fix
            self.result.content = f"**Not checked:** {md_escape(e)}"
            self._notify("warning", f"Open-loop check: {e}")
        except Exception as e:  # the policy threw or returned NaN: shown, logged, the app runs on
            log.exception("open-loop check of %s failed", label)
            self.result.content = f"**The policy failed:** {md_escape(f'{type(e).__name__}: {e}')}"
            self._notify("error", f"Open-loop check of {label} failed: {type(e).__name__}: {e}")

    def _check(self, label: str, spec: str, root: Path, horizon: int) -> None:
        policy = self._load(spec)
        if policy.needs_cubes:
            raise DiagnoseError(
                f"{label} reads the sim's cube poses, not camera frames: there is no recorded "
                "input to check it on; choose a learned policy"
            )

        def step(done: int, total: int) -> None:
            self.bar.value = 100.0 * done / max(1, total)

        self.result.content = f"checking {md_escape(label)} on {md_escape(root.name)} ..."
        r = open_loop(
            policy, root, stride=STRIDE, max_frames=DIAGNOSE_FRAMES, horizon=horizon,
            on_frame=step,
        )  # fmt: skip
        self._last = r
        self.result.content = result_markdown(label, root.name, r)
        self._draw()
        self._notify("info", f"Open-loop check of {label}: normalised error {r.error:.2f}")

    def _draw(self) -> None:
        """Plot the chosen joint of the last check (checked frames, episodes left to right)."""
        r, name = self._last, self.gate.read(self.joint)
        if r is None or name not in FEATURE_NAMES:
            return
        j = FEATURE_NAMES.index(name)
        x = np.arange(len(r.frame), dtype=np.float64)
        self.plot.data = (x, r.recorded[:, j].astype(np.float64), r.predicted[:, j].copy())
        unit = "[0..100]" if j == 5 else "[deg]"
        self.plot.title = f"{name} {unit}: error {r.joint_error[j]:.2f}"


__all__ = ["DiagnoseView", "result_markdown"]
