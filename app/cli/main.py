"""`smolvla-playground`: the command line. Each subcommand lives in its own module, which
provides `register(subparsers)`; this file only collects them."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from app.errors import CliError

#: Subcommand modules, in the order `--help` lists them.
COMMANDS = (
    "app.cli.serve",
    "app.cli.evaluate",
    "app.cli.demos",
    "app.cli.finetune",
    "app.cli.blend",
    "app.cli.diagnose",
    "app.cli.pretrain",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="smolvla-playground",
        description="A browser playground for SmolVLA on a simulated SO-100 arm.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)  # a missing module is a broken install
    return parser


def _import_mujoco() -> None:
    """Import MuJoCo once, up front, turning a broken OpenGL setup into one clear message."""
    try:
        import mujoco  # noqa: F401
    except Exception as e:  # PyOpenGL raises ImportError, AttributeError or OSError here
        from scenes import EGL_HINT

        gl = os.environ.get("MUJOCO_GL", "<unset>")
        raise CliError(EGL_HINT.format(gl=gl) + f" ({type(e).__name__}: {e})") from e


def main(argv: list[str] | None = None) -> int:
    import app  # noqa: F401  (selects MUJOCO_GL=egl before mujoco loads)
    from policy.data.realtime import no_realtime

    no_realtime()  # before any thread starts: none of them may turn SCHED_FIFO (realtime.py)

    try:
        _import_mujoco()
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
