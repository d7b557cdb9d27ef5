"""What every command module shares: exit codes, durations as the CLI prints them, the check
of a numeric option's bounds, the help's conventions (`-h`, whole command summaries, no Python
types) and the `pause` policy's question to the operator. It imports no command module, so `cli` and the
modules it registers (`cli_shared`, `cli_analysis`, ...) can all use it without a circle."""

from __future__ import annotations

import sys
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from flexflip_cli.durations import hms  # noqa: F401 - the one format of durations, for every command

EXIT_OK, EXIT_INPUT, EXIT_HARDWARE, EXIT_STORAGE, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


# Options several commands share, defined once.
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as one JSON object.")]
NBootOpt = Annotated[int, typer.Option(help="Bootstrap replicates / parameter draws (0: no intervals).")]
ResampleSeedOpt = Annotated[int, typer.Option(help="Seed of the resampling.")]
YesOpt = Annotated[bool, typer.Option(
    "--yes", "-y", help="Real rig: start moving without asking (needed without a terminal).")]


# `-h` as well as `--help`, on every command (a group's setting is inherited by its commands).
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}


def summary(command: Any) -> str:
    """A command's line in its group's list: the first paragraph of its help, whole."""
    text = command.short_help or (command.help or "").split("\n\n")[0]
    return " ".join(text.split())


# typer's type labels as help words, as click names them.
_METAVARS = {"int": "INTEGER", "float": "NUMBER", "str": "TEXT", "path": "PATH", "Path": "PATH", "bool": "BOOLEAN"}


def _metavar(label: str) -> str:
    """`<list[Path]>` -> `PATH`, `<int>` -> `INTEGER`; a label of choices (`a|b`) stays as it is."""
    inner = label.strip("<>").removeprefix("list[").removesuffix("]")
    return _METAVARS.get(inner, inner.upper() if inner.isidentifier() else inner)


def _plain_metavars(command: Any) -> None:
    """Help in words, not Python types: `--profile PATH`, `RUNS...` rather than `<list[Path]>`."""
    from typer.core import TyperArgument, TyperOption

    for param in command.params:
        if isinstance(param, TyperOption) and not (param.is_flag or param.count) and param.metavar is None:
            param.metavar = _metavar(param.display_type(None))
        elif isinstance(param, TyperArgument):
            if param.metavar is None:
                param.metavar = param.name.upper()
            # The name says what to give; typer would add its annotation (`<list[Path]>`) after it.
            param.display_type_rich = lambda ctx: None


class FlexflipGroup(TyperGroup):
    """The command groups of flexflip: each command listed with its whole summary (typer cuts them
    at 45 characters or the first full stop, "Fig."), and every command's help without types."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for command in self.commands.values():
            if not isinstance(command, TyperGroup):
                _plain_metavars(command)

    def format_commands(self, ctx: Any, formatter: Any) -> None:
        rows = [(name, summary(cmd)) for name in self.list_commands(ctx)
                if (cmd := self.get_command(ctx, name)) is not None and not cmd.hidden]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def result_json(run: str, result: Any) -> dict[str, Any]:
    """How a sweep (or a worker's share of a shared run) ended, as `--json` prints it."""
    c = result.counts
    judged = c.get("success", 0) + c.get("failure", 0)
    return {"run": run, "status": result.status, "done": result.done, "total": result.total,
            "counts": {**dict.fromkeys(("success", "failure", "fault", "excluded"), 0), **c},
            "success_rate": c.get("success", 0) / judged if judged else None,
            "rig_time_s": round(result.rig_time_s, 3), "wall_s": round(result.wall_s, 3), "message": result.message or None}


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


def confirm_real_start(prof: Any, n_trials: int | None, rig_time_s: float | None, *, yes: bool,
                       what: str = "sweep") -> None:
    """Before a real rig's first move: the plan (trials, rig time, devices) and a question at a
    terminal; `--yes` skips it; without a terminal and without `--yes`, InputError. A mock rig or a
    dry run moves nothing real and is never asked about."""
    from flexflip_cli.errors import InputError

    if prof.is_mock or yes:
        return
    if not sys.stdin.isatty():
        raise InputError(f"{prof.name} drives a real rig and there is no terminal to ask before the arm moves; "
                         "add --yes to start it (or --dry-run)")
    devices = prof.devices
    arm = devices.get("arm", "?")
    if arm != "mock":
        arm += f" at {prof.section('arm').get('host', '?')}"
    lines = [f"flexflip: {what} on a real rig (profile {prof.name})",
             f"  profile    {prof.source}",
             f"  trials     {n_trials if n_trials is not None else 'those left in the shared run'}",
             f"  rig time   ≈ {hms(rig_time_s) if rig_time_s is not None else 'unknown'}",
             f"  devices    arm {arm}, regulators {devices.get('regulators', '?')},",
             f"             camera {devices.get('camera', '?')}, localizer {devices.get('localizer', '?')}, "
             f"judge {devices.get('judge', '?')}"]
    typer.echo("\n".join(lines), err=True)
    if not typer.confirm("Start moving the arm?", default=False, err=True):
        raise InputError("not started: the answer was no (nothing was written)")
