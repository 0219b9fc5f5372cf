"""Static assets the app serves or exports, kept in the repository's `web/` folder.

`web/` is a package (`web/__init__.py`) whose files are package data, so the assets load the
same from a checkout, an editable install and a wheel."""

from __future__ import annotations

import json
from importlib.resources import files
from typing import Any


def read_text(name: str) -> str:
    """A file from `web/` (names are fixed by the code, never taken from the browser)."""
    path = files("web") / name
    if not path.is_file():
        raise FileNotFoundError(f"missing web asset {name} in {files('web')}: incomplete install?")
    return path.read_text(encoding="utf-8")


def theme() -> dict[str, Any]:
    return json.loads(read_text("theme.json"))
