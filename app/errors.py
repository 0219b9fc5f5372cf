"""Errors the CLI and UI show to users as one clear line."""


class CliError(Exception):
    """A user error (bad argument, missing file): printed as one line, exit code 2."""
