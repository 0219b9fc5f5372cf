"""The dependency direction is the architecture: scenes <- policy <- app, and viser only where the
browser is (`app/ui/`, `app/classroom/`). Checked on every module's imports (AST, so an import
inside a function counts too)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VISER_ALLOWED = ("app/ui/", "app/classroom/")
#: top-level package -> the packages it must never import
FORBIDDEN = {
    "scenes": {"torch", "lerobot", "viser", "policy", "app"},
    "policy": {"viser", "app"},
    "plugins": {"viser", "app"},  # the lerobot env plugin wraps scenes/ and policy.features
    "app": set(),
}


def imported_roots(path: Path) -> set[str]:
    """The top-level names `path` imports (absolute imports only; we use no relative ones)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    roots: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def violations() -> list[str]:
    found = []
    for package, forbidden in FORBIDDEN.items():
        for path in modules(package):
            rel = path.relative_to(ROOT).as_posix()
            roots = imported_roots(path)
            bad = roots & forbidden
            if "viser" in roots and not rel.startswith(VISER_ALLOWED):
                bad.add("viser")
            found += [f"{rel} imports {name}" for name in sorted(bad)]
    return found


def test_no_module_imports_against_the_dependency_direction() -> None:
    assert violations() == []


def test_the_check_sees_a_violation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Positive control: a viser import in app/runtime and a torch import in scenes are found."""
    for rel, line in (
        ("app/runtime/x.py", "import viser\n"),
        ("scenes/y.py", "def f():\n    import torch\n"),
    ):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(line)
    (tmp_path / "policy").mkdir()
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert violations() == ["scenes/y.py imports torch", "app/runtime/x.py imports viser"]


def test_the_viser_modules_are_where_the_browser_is() -> None:
    """Where viser is imported at all: only under app/ui and app/classroom (and tests)."""
    users = {p.relative_to(ROOT).as_posix() for p in modules("app") if "viser" in imported_roots(p)}
    assert users, "no module imports viser: is the check reading the right tree?"
    assert all(u.startswith(VISER_ALLOWED) for u in users), users
