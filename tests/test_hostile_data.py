"""Data that cannot be pulled from under a job: reserved names, trash of a dataset in use,
exports serialised and written atomically, task texts from disk escaped in the datasets table,
the loss plot sent only when it grows (bounded), and a finetune that trains on a snapshot while
a student saves into its dataset."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser

from app.limits import DATASET_NAME_MAX_CHARS, LOSS_PLOT_POINTS
from app.ui.panels.record import datasets_markdown
from app.ui.playground import Playground, ServeConfig
from policy.data.store import held, list_datasets, trash_dataset
from policy.data.writer import NAME_MAX_CHARS, DatasetNameError, DatasetWriter, validate_name
from tests.support.wire_client import WireClient, strings, wait_for
from tests.test_train_offline import synthetic_images


def write_demos(data: Path, name: str, task: str, episodes: int = 1, ticks: int = 8) -> Path:
    writer = DatasetWriter(data, name)
    for ep in range(episodes):
        frames = []
        for t in range(ticks):
            state = np.array([t, -t, 2 * t, 0, 5, 50 + ep], np.float32)  # SO-100 units
            frames.append((state, state + 1.0, synthetic_images(t)))
        writer.write_episode(frames, task)
    return writer.root


@pytest.mark.parametrize("name", ["runs", "RUNS", "Replays", "replays", ".trash", ".Trash"])
def test_reserved_names_are_refused(name: str) -> None:
    with pytest.raises(DatasetNameError):
        validate_name(name)


def test_names_and_limits_agree() -> None:
    assert NAME_MAX_CHARS == DATASET_NAME_MAX_CHARS
    assert validate_name("x" * NAME_MAX_CHARS) and validate_name("runs2") == "runs2"
    with pytest.raises(DatasetNameError, match="1-64"):
        validate_name("x" * (NAME_MAX_CHARS + 1))


@pytest.fixture
def data(tmp_path: Path) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    return d


def test_trash_refuses_a_dataset_held_by_a_reader(data: Path) -> None:
    write_demos(data, "demos", "put the red cube in the bin")
    with held([data / "demos"]):  # as a finetune holds it while it copies it
        with pytest.raises(DatasetNameError, match="in use"):
            trash_dataset(data, "demos")
    assert trash_dataset(data, "demos").parent == data / ".trash"


def test_task_texts_from_disk_are_escaped_in_the_table(data: Path) -> None:
    """Anyone who could save could have written any task text into a dataset."""
    task = "<img src=x onerror=alert(1)> **bold** | cell"
    write_demos(data, "evil", task)
    assert list_datasets(data)[0].tasks == (task,)
    table = datasets_markdown(data)
    assert "<img" not in table and "**bold**" not in table
    assert "&lt;img src=x onerror=alert(1)&gt; \\*\\*bold\\*\\* \\| cell" in table
    assert table.count("|") - table.count("\\|") == 3 * 5  # header, rule, one row: 5 bars each


@pytest.fixture
def classroom(data: Path) -> Iterator[Playground]:
    app = Playground(ServeConfig(port=0, data_dir=data))
    app.start()
    try:
        yield app
    finally:
        app.stop()


def test_the_panel_will_not_trash_a_dataset_in_use(classroom: Playground, data: Path) -> None:
    app = classroom
    write_demos(data, "demos", "put the red cube in the bin")
    app.record_panel.refresh_datasets()
    app.record_panel.to_delete.value = "demos"
    with held([data / "demos"]):
        app.record_panel._guard(app.record_panel.delete)
    assert "in use" in app.record_panel.message.content and (data / "demos").is_dir()
    # a running finetune that uses it: the panel asks the finetune panel
    app.finetune_panel.datasets_in_use = lambda name: "a finetune trains on it"  # type: ignore
    app.record_panel._guard(app.record_panel.delete)
    assert "a finetune trains on it" in app.record_panel.message.content
    assert (data / "demos").is_dir()


def test_exports_run_one_at_a_time_and_appear_whole(classroom: Playground, data: Path) -> None:
    app, panel = classroom, classroom.record_panel
    client = WireClient(app.port)
    wait_for(lambda: app.server.get_clients(), "the browser", 60)
    app.recorder.start("put the red cube in the bin")
    ticks = app.sim.stats().ticks
    wait_for(lambda: app.sim.stats().ticks > ticks + 10, "a few recorded ticks", 30)
    app.recorder.stop()
    export = panel.export_button._impl.uuid
    for _ in range(3):  # three clicks at once: one export runs, the others are refused
        client.gui(export, value=True)
    path = data / "replays" / "demos-unsaved.html"
    seen: list[bool] = []
    end = time.monotonic() + 300
    while panel.exported is None and time.monotonic() < end:
        if path.exists():  # never a partial page under the final name
            seen.append(path.read_text(encoding="utf-8").rstrip().endswith("</html>"))
        time.sleep(0.05)
    assert panel.exported == path and all(seen)
    assert path.read_text(encoding="utf-8").rstrip().endswith("</html>")
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary left
    told = [s for m in client.messages() for s in strings(m) if "an export is running" in s]
    assert told, "the second click was not told"
    client.close()


def test_the_loss_plot_is_sent_when_it_grows_and_bounded(data: Path) -> None:
    from app.runtime.policy_runtime import PolicyRuntime
    from app.ui.panels.finetune import FinetunePanel
    from policy.expert.scripted import ScriptedExpert
    from policy.runtime.controller import AsyncConfig
    from policy.train.job import FinetuneProgress
    from scenes.env import TabletopEnv

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    env = TabletopEnv()
    runtime = PolicyRuntime(env.model, ScriptedExpert(env.model), AsyncConfig())
    try:
        panel = FinetunePanel(server, runtime, data, lambda level, text: None)
        client = WireClient(server.get_port())
        wait_for(lambda: server.get_clients(), "the browser")
        plot = panel.plot._impl.uuid

        def plot_updates() -> list[dict]:
            return [
                m
                for m in client.messages()
                if m.get("type") == "GuiUpdateMessage"
                and m.get("uuid") == plot
                and "data" in m["updates"]
            ]

        def progress(n: int) -> FinetuneProgress:
            loss = tuple((i, 1.0 / (i + 1)) for i in range(n))
            return FinetuneProgress("running", n, 20_000, loss, None, 1.0, (), None)

        for _ in range(5):  # five polls of the same history: sent once
            panel._show(progress(10))
            time.sleep(0.1)  # (viser coalesces updates within 1/60 s: keep them apart)
        panel._show(progress(20_000))  # a long run: bounded
        wait_for(lambda: len(plot_updates()) == 2, "two plot updates")
        time.sleep(0.5)
        updates = plot_updates()
        assert len(updates) == 2
        steps, losses, *_ = panel.plot.data  # what that second update carried
        assert len(steps) == len(losses) <= LOSS_PLOT_POINTS
        assert steps[0] == 0 and steps[-1] == 19_999  # the first and the newest point kept
        client.close()
    finally:
        runtime.close()
        server.stop()


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a tiny SmolVLA trained for 2 steps on 2 shared cores, plus saves
def test_saving_into_a_dataset_during_a_finetune_leaves_the_run_valid(
    data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A student saves an episode into the dataset a finetune was started on: the run trains
    on its snapshot (the episodes there at the start), finishes with a loadable checkpoint, and
    the new episode is in the dataset afterwards."""
    import policy.train.job as finetune
    from policy.train.job import FinetuneJob, FinetuneRequest

    monkeypatch.setattr(finetune, "DEFAULT_CACHE", data.parent / "cache")
    root = write_demos(data, "demos", "put the red cube in the bin", episodes=2, ticks=50)
    job = FinetuneJob(
        FinetuneRequest(
            datasets=(root,), policy="tiny", steps=2, batch_size=2, out_dir=data / "runs" / "r1"
        ),
        lock_path=data.parent / "finetune.lock",
    )
    job.start()
    saved = threading.Event()

    def student() -> None:  # saves once the job trains (its snapshot taken)
        end = time.monotonic() + 600
        while job.progress().state == "preparing" and time.monotonic() < end:
            time.sleep(0.05)
        write_demos(data, "demos", "put the red cube in the bin", episodes=1)
        saved.set()

    threading.Thread(target=student, daemon=True).start()
    p = job.wait(900)
    assert p.state == "done", (p.error, p.log_tail[-10:])
    assert saved.wait(300)
    from policy.train.data import read_dataset

    assert [d.episodes for d in list_datasets(data) if d.name == "demos"] == [3]  # saved
    assert read_dataset(job.merged_root).episodes == 2  # the run's snapshot: as at the start
    assert p.checkpoint is not None and (p.checkpoint / "model.safetensors").is_file()
