"""`smolvla-playground`: the command line. Each subcommand lives in its own module, which
provides `register(subparsers)`; this file only collects them."""

from __future__ import annotations

import argparse
import importlib
import sys

from app.errors import CliError

#: Subcommand modules, in the order `--help` lists them.
COMMANDS = ("app.serve", "app.evaluate", "app.demos")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="smolvla-playground",
        description="A browser playground for SmolVLA on a simulated SO-100 arm.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # not written yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
