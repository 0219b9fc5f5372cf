"""The recording panel: task text, dataset name, Start / Stop / Review / Save / Discard, a save
progress bar, "Export HTML replay", and the list of datasets under the data directory.

Buttons only call `Recorder` methods (which record the request, never block) or start worker
threads; the panel's own thread refreshes the status, the progress bar and the task text
(prefilled from the last instruction) at `rate_hz`. Every failure is shown in the panel and sent
to `notify`. Text from people or from disk (task, dataset names, error messages) is escaped
(`app.ui.text.md_escape`) before it enters the panel's markdown. Save and Export are rate
limited per browser; one export runs at a time and its page is written under a temporary name,
then renamed into place, so a replay file is whole or absent. A dataset that a running finetune
uses (`in_use`) or a writer holds is not moved to the trash.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from pathlib import Path

import viser

from app.classroom.checks import Refused, check_text
from app.classroom.gate import EVERYONE, Gate
from app.classroom.roles import Right
from app.limits import DATASET_NAME_MAX_CHARS, TASK_MAX_CHARS
from app.runtime.recorder import Episode, Recorder, RecorderError
from app.ui.meshes import BodyMesh
from app.ui.refresh import RefreshLoop
from app.ui.replay import GhostReplay, export_html
from app.ui.text import md_escape
from policy.data.store import list_datasets, trash_dataset
from policy.data.writer import DatasetNameError, EmptyEpisodeError, validate_name
from policy.features import FPS

log = logging.getLogger(__name__)
USER_ERRORS = (RecorderError, DatasetNameError, EmptyEpisodeError, ValueError)


def datasets_markdown(data_dir: Path) -> str:
    """The dataset list as a markdown table (episodes, frames, seconds at the dataset fps)."""
    rows = list_datasets(data_dir)
    if not rows:
        return f"_no datasets yet in_ {md_escape(data_dir)}"
    lines = ["| dataset | episodes | frames | tasks |", "|---|---:|---:|---|"]
    for d in rows:  # names and tasks come from disk: anyone who could save could write them
        tasks = "; ".join(md_escape(t, 120) for t in d.tasks[:3])
        tasks += " ..." if len(d.tasks) > 3 else ""
        secs = d.frames / d.fps  # [s]
        name = md_escape(d.name)
        lines.append(f"| {name} | {d.episodes} | {d.frames} ({secs:.0f} s) | {tasks} |")
    return "\n".join(lines)


class RecordPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        recorder: Recorder,
        meshes: list[BodyMesh],
        last_instruction: Callable[[], str],
        on_datasets_changed: Callable[[], None],
        notify: Callable[[str, str], None],
        rate_hz: float = 4.0,
        gate: Gate | None = None,
        in_use: Callable[[str], str | None] = lambda name: None,
    ) -> None:
        """`gate` decides which browsers may record and delete (default: everyone);
        `in_use(name)` says why a dataset may not be trashed now (None: it may)."""
        self.server, self.recorder = server, recorder
        self.gate = gate or Gate.open(server)
        self.meshes = meshes
        self._last_instruction, self._notify = last_instruction, notify
        self._datasets_changed = on_datasets_changed  # a save or a trash: other lists follow
        self.ghost = GhostReplay(server, recorder.model, meshes)
        self.exported: Path | None = None
        self._in_use = in_use
        self._export_lock = threading.Lock()  # one export at a time
        self._refresh_lock = threading.Lock()  # the list: buttons, saves, the refresh thread
        self._seen_instruction = ""
        self._build()
        self._loop = RefreshLoop("record-panel", rate_hz, self.refresh)

    # ---- GUI -------------------------------------------------------------------------------------
    def _build(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Record"):
            self.task = gui.add_text("Task", self._last_instruction())
            self.dataset = gui.add_text("Dataset", "demos", hint="1-64 of A-Z a-z 0-9 _ -")
            self.start_button = gui.add_button("Start recording", color="red")
            self.stop_button = gui.add_button("Stop recording")
            self.review_button = gui.add_button("Review", hint="Replay the episode as a ghost")
            self.save_button = gui.add_button("Save episode", color="green")
            self.discard_button = gui.add_button("Discard episode")
            self.export_button = gui.add_button("Export HTML replay")
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.message = gui.add_markdown("Press **Start recording**, demonstrate, **Stop**.")
        with gui.add_folder("Datasets"):
            self.refresh_button = gui.add_button("Refresh list")
            self.table = gui.add_markdown(datasets_markdown(self.recorder.data_dir))
            self.to_delete = gui.add_dropdown("Dataset to delete", self._dataset_names())
            self.delete_button = gui.add_button(
                "Move to trash", hint="Teacher only; kept in <data dir>/.trash", color="red"
            )
        gate, drive, teach = self.gate, Right.DRIVE, Right.TEACH
        gate.value(self.task, drive, max_len=TASK_MAX_CHARS)
        gate.value(self.dataset, drive, max_len=DATASET_NAME_MAX_CHARS)
        gate.value(self.to_delete, teach)
        for button, action, right, rate in (
            (self.start_button, self.start, drive, None),
            (self.stop_button, self.stop, drive, None),
            (self.review_button, self.review, drive, None),
            (self.save_button, self.save, drive, "save"),
            (self.discard_button, self.discard, drive, None),
            (self.export_button, self.export, drive, "export"),
            (self.delete_button, self.delete, teach, None),
            (self.refresh_button, self.refresh_datasets, EVERYONE, "refresh"),
        ):
            gate.button(button, right, lambda _, a=action: self._guard(a), action=rate)

    def _guard(self, action: Callable[[], None]) -> None:
        """Run a button's action; a refusal or failure is shown, never swallowed."""
        try:
            action()
        except USER_ERRORS as e:
            self._say("warning", str(e))
        except Exception as e:
            log.exception("record panel action failed")
            self._say("error", f"{type(e).__name__}: {e}")

    def _say(self, level: str, text: str) -> None:
        """`text` (plain, may quote user text) to the panel's message line and `notify`."""
        safe = md_escape(text)
        self.message.content = f"**{level.capitalize()}:** {safe}" if level != "info" else safe
        self._notify(level, text)

    # ---- actions ---------------------------------------------------------------------------------
    def start(self) -> None:
        try:
            task = check_text(self.gate.read(self.task), TASK_MAX_CHARS)
        except Refused as e:
            raise RecorderError(f"Task: {e.reason}") from None
        self.ghost.stop()
        self.recorder.start(task)
        self.message.content = f"**Recording:** {md_escape(self.recorder.task)}"

    def stop(self) -> None:
        ep = self.recorder.stop()
        self.message.content = (
            f"**Stopped:** {ep.frames} frames ({ep.duration_s:.1f} s). Review, Save or Discard."
        )

    def review(self) -> None:
        ep = self.recorder.episode
        if ep is None or ep.frames == 0:
            raise RecorderError("nothing to review: record an episode first")
        self.ghost.play(ep.qpos)
        self.message.content = f"**Reviewing:** {ep.frames} frames (the ghost arm)"

    def save(self) -> None:
        name = validate_name(str(self.gate.read(self.dataset)).strip())
        self.ghost.stop()
        job = self.recorder.save(name)
        self.progress.value, self.progress.visible = 0.0, True
        self.message.content = f"**Saving** {job.frames} frames to {md_escape(name)} ..."

    def discard(self) -> None:
        self.ghost.stop()
        self.recorder.discard()
        self.message.content = "Episode discarded."

    def export(self) -> None:
        ep = self.recorder.episode
        if ep is None or ep.frames == 0:
            raise RecorderError("nothing to export: record an episode first")
        saved = self.recorder.last_saved
        typed = str(self.gate.read(self.dataset)).strip()
        name, index = saved if saved is not None else (typed, "unsaved")
        validate_name(name)
        path = self.recorder.data_dir / "replays" / f"{name}-{index}.html"
        if not self._export_lock.acquire(blocking=False):
            raise RecorderError("an export is running; wait for it to finish")
        try:
            self.message.content = f"**Exporting** the replay to {md_escape(path)} ..."
            threading.Thread(
                target=self._export, args=(ep, path, name, index), name="export", daemon=True
            ).start()
        except BaseException:
            self._export_lock.release()
            raise

    def _export(self, ep: Episode, path: Path, name: str, index: object) -> None:
        """Worker: holds the export lock; the page appears under its name only when whole."""
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            title = f"{name} #{index}"
            export_html(self.recorder.model, self.meshes, ep.qpos, tmp, title, ep.task)
            os.replace(tmp, path)
            self.exported = path
            self._say("info", f"Replay written: {path} (open it in a browser)")
        except Exception as e:
            log.exception("export failed")
            self._say("error", f"export failed: {e}")
        finally:
            tmp.unlink(missing_ok=True)
            self._export_lock.release()

    def delete(self) -> None:
        """Move the chosen dataset to the trash folder (the teacher's clean-up)."""
        name = self.gate.read(self.to_delete)
        if name not in self._dataset_names():
            raise DatasetNameError("pick a dataset to delete")
        busy = self._in_use(name)
        if busy:
            raise DatasetNameError(f"dataset {name!r} is in use ({busy}); try again later")
        dest = trash_dataset(self.recorder.data_dir, name)
        self.refresh_datasets()
        self._datasets_changed()
        self._say("info", f"Dataset {name} moved to {dest}.")

    def _dataset_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in list_datasets(self.recorder.data_dir)) or ("(none)",)

    def refresh_datasets(self) -> None:
        with self._refresh_lock:
            self.table.content = datasets_markdown(self.recorder.data_dir)
            names = self._dataset_names()
            if tuple(self.to_delete.options) != names:
                self.to_delete.options = names

    # ---- refresh ---------------------------------------------------------------------------------
    def start_thread(self) -> None:
        self._loop.start()

    def stop_thread(self) -> None:
        self._loop.stop()
        self.ghost.stop()

    def refresh(self) -> None:
        rec = self.recorder
        instruction = self._last_instruction()
        if instruction and instruction != self._seen_instruction and rec.state != "recording":
            self._seen_instruction = instruction
            self.task.value = instruction  # prefill from the last instruction
        if rec.state == "recording":
            n = rec.frames
            extra = " (**limit reached**, Stop now)" if rec.truncated else ""
            self.message.content = f"**Recording** {n} frames ({n / FPS:.1f} s){extra}"
        elif rec.interrupted:
            msg, rec.interrupted = rec.interrupted, ""
            self._say("warning", f"{msg}: {rec.frames} frames kept for review")
        job = rec.job
        if job is not None and self.progress.visible:
            self.progress.value = 100.0 * job.progress
            if not job.done.is_set():
                self.message.content = f"**Saving** to {md_escape(job.dataset)}: {job.describe()}"
            if job.done.is_set():
                self.progress.visible = False
                if job.error is not None:
                    self._say("error", f"saving to {job.dataset!r} failed: {job.error}")
                else:
                    t = job.timing
                    assert t is not None
                    self._say(
                        "info",
                        f"Saved episode {t.episode_index} ({t.frames} frames) to "
                        f"{job.dataset} in {t.total_s:.1f} s",
                    )
                self.refresh_datasets()
                self._datasets_changed()
