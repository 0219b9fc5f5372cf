"""Who serves with roles on: loopback detection and where the teacher passcode comes from."""

from __future__ import annotations

import pytest

from app.classroom.gate import PASSCODE_ENV, is_loopback, resolve_passcode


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
    code, generated = resolve_passcode("0.0.0.0", None)
    assert generated and code is not None and len(code) == 6 and code.isdigit()


def test_passcode_from_flag_then_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(PASSCODE_ENV, "from-env")
    assert resolve_passcode("0.0.0.0", "from-flag") == ("from-flag", False)
    assert resolve_passcode("0.0.0.0", None) == ("from-env", False)
    assert resolve_passcode("127.0.0.1", None) == ("from-env", False)  # roles on loopback too


def test_a_short_passcode_is_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main

    assert main(["serve", "--port", "0", "--teacher-passcode", "ab"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "4 to 64 characters" in err and "\n" not in err
