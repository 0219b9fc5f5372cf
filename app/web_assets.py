"""Static assets the app serves or exports, kept in the repository's `web/` folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

WEB_DIR = Path(__file__).resolve().parent.parent / "web"


def read_text(name: str) -> str:
    """A file from `web/` (names are fixed by the code, never taken from the browser)."""
    path = WEB_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"missing web asset {path}; is the checkout complete?")
    return path.read_text(encoding="utf-8")


def theme() -> dict[str, Any]:
    return json.loads(read_text("theme.json"))
