"""`flexflip status` of a run (a run directory or a shared run): its progress and state, alive or not,
for a person or a script; and `flexflip stop`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import typer

from flexflip_cli.errors import FlexflipError, InputError
# What a run's status is made of (stores/reading.py), under the names it had here.
from flexflip_cli.stores.reading import (  # noqa: F401
    design_line, find_runs, format_runs, last_decision, read_state_table, run_kind, run_status_json, run_summary,
    sentinel_summary, shared_run_summary, snapshot)


def show_status(source: Any, *, watch: bool, interval_s: float, as_json: bool, max_updates: int = 0) -> None:
    """`flexflip status`: print the state of a run directory or a shared run (once, or until a
    final state with `watch`, every `interval_s`, which the command has checked)."""
    from flexflip_cli.stores.reading import status_report

    updates = 0
    while True:
        try:
            report = status_report(source)
        except FlexflipError as exc:
            typer.echo(f"flexflip: error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        typer.echo(json.dumps(report.doc) if as_json else report.text)
        updates += 1
        if not watch or report.final or (max_updates and updates >= max_updates):
            return
        if not as_json:
            typer.echo("")
        time.sleep(interval_s)


# --- flexflip stop: ask a running sweep to finish its trial and stop ---------------------------


def request_stop(run: Path) -> Any:
    """Send the sweep that owns `run` what a first Ctrl-C sends it: finish the current trial, make
    the rig safe, record, stop (resumable). Only its own host can; anything else is bad input."""
    import os
    import signal

    from flexflip_cli.run_state import owner_alive, this_process

    st, live, _ = snapshot(run)
    if live.final or live.process_gone:
        raise InputError(f"{run} is {live.describe()}: no sweep to stop")
    owner = live.owner
    if owner is None:
        raise InputError(f"{run} is {live.state} but names no sweep process; nothing to stop")
    if owner.host != this_process().host:
        raise InputError(f"{run} is swept on {owner.host} (pid {owner.pid}); run `flexflip stop {run}` there")
    if not owner_alive(owner):
        raise InputError(f"{run}: its sweep process {owner.pid} is gone; nothing to stop (resume with --resume)")
    try:
        os.kill(owner.pid, signal.SIGINT)
    except ProcessLookupError:
        raise InputError(f"{run}: its sweep process {owner.pid} is gone; nothing to stop") from None
    except PermissionError:
        raise InputError(f"{run}: not allowed to signal its sweep (pid {owner.pid}, another user's)") from None
    return owner


def wait_stopped(run: Path, interval_s: float = 0.2) -> Any:
    """The run's liveness once its sweep has stopped (a final state, or its process gone)."""
    while True:
        _, live, _ = snapshot(run)
        if live.final or live.process_gone:
            return live
        time.sleep(interval_s)
