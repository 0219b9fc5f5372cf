"""Take the README screenshot from the real app in Debian Chromium: start the playground, run an
instruction with some added latency so the queue and the planned path show, and save a PNG.

Run: `.venv/bin/python scripts/screenshot.py [--out docs/screenshot.png]`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.playground import Playground, ServeConfig  # noqa: E402
from tests.browser import browser_page, close_notifications, gui_input  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshot.png"))
    ap.add_argument("--instruction", default="put the red cube in the bin")
    ap.add_argument("--latency", type=float, default=0.5, help="added latency [s] per chunk")
    ap.add_argument("--wait", type=float, default=2.0, help="seconds after Run")
    args = ap.parse_args()
    app = Playground(ServeConfig(port=0, seed=3))
    app.start()
    try:
        app.runtime.set_latency(args.latency)
        with browser_page(f"http://127.0.0.1:{app.port}", 1400, 900) as page:
            time.sleep(3)
            box = gui_input(page, "Instruction")
            box.fill(args.instruction)
            page.keyboard.press("Enter")
            time.sleep(args.wait)
            close_notifications(page)
            time.sleep(0.5)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            print(f"wrote {args.out}")
    finally:
        app.stop()


if __name__ == "__main__":
    main()
