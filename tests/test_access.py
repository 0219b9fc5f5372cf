"""Who serves with roles on: loopback detection and where the teacher passcode comes from."""

from __future__ import annotations

import pytest

from app.classroom.gate import PASSCODE_ENV, PASSCODE_FILE_ENV, is_loopback, resolve_passcode
from app.limits import GENERATED_PASSCODE_CHARS, PASSCODE_ALPHABET


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.20", False),
        ("example.org", False),
    ],
)
def test_is_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_loopback_needs_no_passcode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PASSCODE_ENV, raising=False)
    assert resolve_passcode("127.0.0.1", None) == (None, False)  # open access, no prompt


def test_passcode_generated_off_loopback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PASSCODE_ENV, raising=False)
    monkeypatch.delenv(PASSCODE_FILE_ENV, raising=False)
    codes = {resolve_passcode("0.0.0.0", None) for _ in range(50)}
    assert all(generated for _, generated in codes)
    assert len(codes) == 50  # random (about 50 bits each)
    for code, _ in codes:
        assert code is not None and len(code) == GENERATED_PASSCODE_CHARS == 10
        assert set(code) <= set(PASSCODE_ALPHABET)
    assert not set(PASSCODE_ALPHABET) & set("0O1IL")  # nothing to misread aloud


def test_passcode_from_flag_then_environment_then_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    secret = tmp_path / "passcode"
    secret.write_text("from-file\nignored second line\n")
    monkeypatch.setenv(PASSCODE_FILE_ENV, str(secret))
    monkeypatch.setenv(PASSCODE_ENV, "from-env")
    assert resolve_passcode("0.0.0.0", "from-flag") == ("from-flag", False)
    assert resolve_passcode("0.0.0.0", None) == ("from-env", False)
    assert resolve_passcode("127.0.0.1", None) == ("from-env", False)  # roles on loopback too
    monkeypatch.delenv(PASSCODE_ENV)
    assert resolve_passcode("0.0.0.0", None) == ("from-file", False)
    secret.write_text("\n")
    with pytest.raises(ValueError, match="first line is empty"):
        resolve_passcode("0.0.0.0", None)
    monkeypatch.setenv(PASSCODE_FILE_ENV, str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="No such file"):
        resolve_passcode("0.0.0.0", None)


def test_a_given_passcode_is_never_printed(tmp_path) -> None:
    """`serve` beyond loopback with the passcode in a file (a Docker secret): the terminal,
    i.e. `docker logs`, never shows it, and roles are on."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from tests.support.child_output import lines_until

    secret = tmp_path / "passcode"
    secret.write_text("s3cret-code\n")
    env = {k: v for k, v in os.environ.items() if k != PASSCODE_ENV}
    env[PASSCODE_FILE_ENV] = str(secret)
    cmd = [sys.executable, "-m", "app.cli.main", "serve", "--host", "0.0.0.0", "--port", "0"]
    cmd += ["--data-dir", str(tmp_path / "data")]
    root = Path(__file__).resolve().parents[1]
    child = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=root, env=env
    )
    try:
        lines = lines_until(child, "Roles are on", timeout_s=180)
    finally:
        child.send_signal(signal.SIGINT)
        try:
            rest, _ = child.communicate(timeout=60)
        finally:
            child.kill()
    out = "\n".join(lines) + rest
    assert any("SmolVLA Playground at" in line for line in lines), out
    assert "s3cret" not in out and "Teacher passcode:" not in out


def test_a_short_passcode_is_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main

    assert main(["serve", "--port", "0", "--teacher-passcode", "ab"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "4 to 64 characters" in err and "\n" not in err
