"""What every command module shares: exit codes, durations as the CLI prints them, the check
of a numeric option's bounds, and the `pause` policy's question to the operator. It imports no command module, so `cli` and the
modules it registers (`cli_shared`, `cli_analysis`, ...) can all use it without a circle."""

from __future__ import annotations

import sys

import typer

EXIT_OK, EXIT_INPUT, EXIT_HARDWARE, EXIT_STORAGE, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


def hms(seconds: float) -> str:
    """`[Dd ]H:MM:SS`, rounded to the second."""
    seconds = max(0, int(round(seconds)))
    d, rem = divmod(seconds, 86400)
    h, rem = divmod(rem, 3600)
    m, s = divmod(rem, 60)
    return (f"{d}d " if d else "") + f"{h:d}:{m:02d}:{s:02d}"


def check_bounds(option: str, value: float, low: float, high: float, *, unit: str = "", low_open: bool = False) -> None:
    """InputError unless `value` is finite and within [low, high] ((low, high] with `low_open`),
    checked before anything is opened, connected or written."""
    import math

    from flexflip_cli.errors import InputError

    if not (math.isfinite(value) and (value > low if low_open else value >= low) and value <= high):
        what = f"> {low:g} and <= {high:g}" if low_open else f"between {low:g} and {high:g}"
        raise InputError(f"{option} must be {what}{unit}, got {value:g}")


def ask_to_continue(reason: str) -> bool:
    """The `pause` policy: ask the operator at a terminal; without one, stop."""
    if not sys.stdin.isatty():
        return False
    typer.echo(f"flexflip: paused: {reason}", err=True)
    return typer.confirm("Rig is safe. Fix the cause, then continue?", default=False, err=True)
