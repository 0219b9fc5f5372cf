"""The wheel ships what a non-editable install needs (web assets) and no test harness."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_wheel_carries_the_web_assets_and_no_tests(tmp_path: Path) -> None:
    build = tmp_path / "build"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         str(ROOT), "-w", str(tmp_path)],
        check=True,
        cwd=tmp_path,
        env={"PATH": "/usr/bin:/bin", "PIP_BUILD": str(build), "HOME": str(tmp_path)},
    )  # fmt: skip
    (wheel,) = tmp_path.glob("smolvla_playground-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for asset in ("web/help.md", "web/theme.json", "web/replay_banner.html"):
        assert asset in names
    assert "app/ui/playground.py" in names and "policy/smolvla/fast/switch.py" in names
    assert not any(n.startswith(("tests/", "benchmarks/")) for n in names)
