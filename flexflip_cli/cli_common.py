"""What every command module shares: exit codes, durations as the CLI prints them, and the
`pause` policy's question to the operator. It imports no command module, so `cli` and the
modules it registers (`cli_shared`, `cli_analysis`, ...) can all use it without a circle."""

from __future__ import annotations

import sys

import typer

from flexflip_cli.durations import hms  # noqa: F401 - the one format of durations, for every command

EXIT_OK, EXIT_INPUT, EXIT_HARDWARE, EXIT_STORAGE, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


def ask_to_continue(reason: str) -> bool:
    """The `pause` policy: ask the operator at a terminal; without one, stop."""
    if not sys.stdin.isatty():
        return False
    typer.echo(f"flexflip: paused: {reason}", err=True)
    return typer.confirm("Rig is safe. Fix the cause, then continue?", default=False, err=True)
