"""Take the README screenshots from the real app in Debian Chromium: start the playground, run an
instruction with some added latency so the queue and the planned path show, and save a PNG;
with `--classroom`, roles on: one browser requests control and runs the instruction, and the
screenshot is what a second (watching) browser sees. `--policy tiny` (or a checkpoint) shows a
SmolVLA once its fast path serves: the counters say which path and threads, the Cameras panel
shows the frames the policy was given.

With `--diagnose DATASET`, the Policy folder's Open-loop check of `--policy` on that dataset;
with `--blend RUN`, its Blend with the starter on that finetune run.

Run: `.venv/bin/python scripts/screenshot.py [--out docs/screenshot.png] [--classroom |
--first-load | --teleop | --diagnose DATASET | --blend RUN] [--policy tiny --latency 0] [--seed 3]`.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.ui.playground import Playground, ServeConfig  # noqa: E402
from tests.browser import (  # noqa: E402
    browser_page,
    browser_pages,
    close_notifications,
    gui_input,
    wait_until,
)


def save(page: Any, args: argparse.Namespace) -> None:
    """Wait `args.wait` [s] after Run, close the notifications, write the PNG to `args.out`."""
    time.sleep(args.wait)
    close_notifications(page)
    time.sleep(0.5)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(args.out))
    print(f"wrote {args.out}")


def classroom(args: argparse.Namespace) -> None:
    app = Playground(ServeConfig(port=0, seed=args.seed, teacher_passcode="4321"))
    app.start()
    try:
        app.runtime.set_latency(args.latency)
        with browser_pages(f"http://127.0.0.1:{app.port}", 2, 1400, 900) as (driver, watcher):
            driver.get_by_role("button", name="Request control").click(force=True)
            wait_until(lambda: app.access.driver is not None, 60, "the seat taken")
            gui_input(driver, "Instruction").fill(args.instruction)
            driver.keyboard.press("Enter")
            wait_until(lambda: "driving now: browser" in watcher.inner_text("body"), 60, "it")
            save(watcher, args)
    finally:
        app.stop()


@contextlib.contextmanager
def one_page(seed: int) -> Iterator[Any]:
    """A default playground on scene `seed` and one Chromium page on it; both closed afterwards."""
    app = Playground(ServeConfig(port=0, seed=seed))
    app.start()
    try:
        with browser_page(f"http://127.0.0.1:{app.port}", 1400, 900) as page:
            yield page
    finally:
        app.stop()


def first_load(args: argparse.Namespace) -> None:
    """What a newcomer sees first: the page as it opens, nothing clicked."""
    with one_page(args.seed) as page:
        save(page, args)


def teleop(args: argparse.Namespace) -> None:
    """A teleop session: Take over, then the jog keys (R up, I forward) move the gripper."""
    with one_page(args.seed) as page:
        time.sleep(3)
        page.get_by_role("button", name="Take over").click()
        page.mouse.click(400, 450)  # focus the 3D view for the hotkeys
        for key in "rrrriiii":
            page.keyboard.press(key)
            time.sleep(0.4)
        save(page, args)


def diagnose(args: argparse.Namespace) -> None:
    """The Policy folder's Open-loop check: `--policy` on the dataset `--diagnose` (copied into
    a fresh data dir), started by a click in the browser; the shot is the sidebar with the
    per-joint errors and the plot of predicted against recorded."""
    import shutil
    import tempfile

    data = Path(tempfile.mkdtemp(prefix="shot-data-"))
    shutil.copytree(args.diagnose, data / args.diagnose.name)
    app = Playground(ServeConfig(port=0, seed=args.seed, data_dir=data))
    app.start()
    try:
        panel = app.finetune_panel
        panel.policy.value = next(o for o in panel.policy.options if o.startswith(args.policy))
        panel.diagnose.joint.value = args.joint
        panel.diagnose.horizon.value = args.horizon
        with browser_page(f"http://127.0.0.1:{app.port}", 1400, 1300) as page:
            time.sleep(3)
            for folder in ("Instruction", "Cameras", "Record", "Finetune"):  # room for it
                with contextlib.suppress(Exception):
                    page.get_by_text(folder, exact=True).first.click(timeout=2000)
            page.get_by_text("Open-loop check", exact=True).first.click()
            page.get_by_role("button", name="Open-loop check").click()
            wait_until(lambda: "normalised error **" in panel.diagnose.result.content, 600, "it")
            time.sleep(1.0)  # the plot's new data
            page.locator(".u-title", has_text=args.joint).scroll_into_view_if_needed()
            print(panel.diagnose.result.content.splitlines()[0])
            save(page, args)
    finally:
        app.stop()
        shutil.rmtree(data, ignore_errors=True)


def blend(args: argparse.Namespace) -> None:
    """The Policy folder's Blend with the starter: the run `--blend` (its newest checkpoint,
    copied into a fresh data dir's runs/) blended at `--share` by a click in the browser; the
    shot is the sidebar with the new run chosen in the Policy list."""
    import shutil
    import tempfile

    data = Path(tempfile.mkdtemp(prefix="shot-data-"))
    last = Path("checkpoints", "last", "pretrained_model")
    shutil.copytree(args.blend / last, data / "runs" / args.blend.name / last)
    app = Playground(ServeConfig(port=0, seed=args.seed, data_dir=data))
    app.start()
    try:
        panel = app.finetune_panel
        panel.policy.value = f"checkpoint: runs/{args.blend.name}"
        panel.blend.share.value = args.share
        with browser_page(f"http://127.0.0.1:{app.port}", 1400, 1100) as page:
            time.sleep(3)
            for folder in ("Instruction", "Cameras", "Record", "Finetune"):  # room for it
                with contextlib.suppress(Exception):
                    page.get_by_text(folder, exact=True).first.click(timeout=2000)
            page.get_by_text("Blend with the starter", exact=True).first.click()
            page.get_by_role("button", name="Blend with the starter").click()
            wait_until(lambda: "of the starter" in panel.blend.result.content, 120, "the blend")
            print(panel.blend.result.content)
            save(page, args)
    finally:
        app.stop()
        shutil.rmtree(data, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshot.png"))
    ap.add_argument("--instruction", default="put the red cube in the bin")
    ap.add_argument("--latency", type=float, default=0.5, help="added latency [s] per chunk")
    ap.add_argument("--wait", type=float, default=2.0, help="seconds after Run")
    ap.add_argument("--classroom", action="store_true", help="a watching browser, roles on")
    ap.add_argument("--first-load", action="store_true", help="the page as it opens")
    ap.add_argument("--teleop", action="store_true", help="Take over and jog with the keys")
    ap.add_argument("--policy", default="scripted", help="scripted, tiny or a checkpoint")
    ap.add_argument("--seed", type=int, default=3, help="the scene's seed (cube layout)")
    ap.add_argument("--diagnose", type=Path, metavar="DATASET",
                    help="the Open-loop check of --policy (a Policy list label's start, e.g. "
                    "starter) on this dataset")  # fmt: skip
    ap.add_argument("--joint", default="shoulder_pan.pos", help="the joint --diagnose plots")
    ap.add_argument("--blend", type=Path, metavar="RUN", help="Blend with the starter on RUN")
    ap.add_argument("--share", type=float, default=0.5, help="--blend's finetune share")
    ap.add_argument("--horizon", type=int, default=0, help="--diagnose's steps ahead")
    args = ap.parse_args()
    for flag, shot in ((args.classroom, classroom), (args.first_load, first_load),
                       (args.teleop, teleop), (args.diagnose, diagnose),
                       (args.blend, blend)):  # fmt: skip
        if flag:
            shot(args)
            return
    app = Playground(ServeConfig(port=0, seed=args.seed, policy=args.policy))
    app.start()
    try:
        switch = getattr(app.runtime.policy, "fast", None)  # SmolVLA: wait for the fast path
        if switch is not None and not switch.wait(timeout=600):
            print(f"note: {app.runtime.policy.speed_status()}")
        app.runtime.set_latency(args.latency)
        with browser_page(f"http://127.0.0.1:{app.port}", 1400, 900) as page:
            time.sleep(3)
            box = gui_input(page, "Instruction")
            box.fill(args.instruction)
            page.keyboard.press("Enter")
            save(page, args)
    finally:
        app.stop()


if __name__ == "__main__":
    main()
