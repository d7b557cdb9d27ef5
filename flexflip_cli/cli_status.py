"""`flexflip status` of a run directory: its progress and state, alive or not, for a person or a script."""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from flexflip_cli.errors import FlexflipError, InputError


def read_state_table(run: Path) -> dict[str, str]:
    """The journal's `state` table, read-only."""
    from flexflip_cli.analysis.journal import connect_readonly

    try:
        conn = connect_readonly(Path(run) / "trials.sqlite")
        try:
            return {row[0]: row[1] for row in conn.execute("SELECT key, value FROM state")}
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise InputError(f"cannot read the journal of {run}: {exc}") from None


def last_decision(run: Path) -> dict[str, Any] | None:
    """An adaptive run's latest design decision (`batches` table); None for a grid sweep."""
    from flexflip_cli.analysis.journal import connect_readonly

    try:
        conn = connect_readonly(Path(run) / "trials.sqlite")
        try:
            row = conn.execute("SELECT decision FROM batches ORDER BY batch DESC LIMIT 1").fetchone()
        finally:
            conn.close()
    except sqlite3.OperationalError:  # no batches table: a grid sweep, or a run older than adaptive sweeps
        return None
    except sqlite3.Error as exc:
        raise InputError(f"cannot read the design decisions of {run}: {exc}") from None
    return json.loads(row[0]) if row else None


def design_line(decision: dict[str, Any]) -> str:
    """One status line for an adaptive run: the latest batch, whether and why the design stopped,
    the x interval and the half-widths against the targets."""
    from flexflip_cli.adaptive.text import targets_text, verdicts_text

    state = (f"done ({decision['reason']})" if decision.get("stop")
             else f"{decision.get('n_chosen', 0)} trials chosen ({decision.get('reason', '')})")
    law = decision.get("law") or {}
    where = f"; x {verdicts_text(law)}" if law else ""
    # One part a line, so each fits a terminal (the stop's reason is kept whole: scripts read it).
    parts = [f"batch {decision.get('batch', 0)}: {state}"] + ([where.lstrip("; ")] if where else [])
    parts.append(targets_text(decision))
    return "design    " + "\n          ".join(parts)


def run_status_json(st: Any, live: Any, sentinel: dict[str, Any] | None,
                    decision: dict[str, Any] | None = None) -> dict[str, Any]:
    """The `status --json` object: the progress counts and the liveness fields."""
    cfg = st.current_config
    return {
        "run": str(st.run_dir),
        "label": st.label,
        **live.to_json(),
        "state_text": live.describe(),
        "planned": st.planned,
        "done": st.done,
        "successes": st.successes,
        "failures": st.failures,
        "faults": st.faults,
        "aborted": st.aborted,
        "excluded": st.excluded,
        "current_trial": st.current_trial,
        "current_config": None if cfg is None else dict(zip(("x_mm", "z_mm", "theta_deg"), cfg)),
        "rig_time_s": st.rig_time_s,
        "eta_s": st.eta_s,
        "updated_at": st.updated_at,
        "sentinel": sentinel,
        # An adaptive run's latest design decision as the journal keeps it (null for a grid sweep).
        "adaptive": None if decision is None else {k: decision.get(k) for k in ("batch", "stop", "reason", "law")},
    }


def sentinel_summary(run: Path) -> dict[str, Any] | None:
    """The sentinel's running rate and chart, replayed from the journal; None without a sentinel."""
    from flexflip_cli.analysis.journal import connect_readonly, read_manifest

    spec = read_manifest(run).get("sentinel")
    if not isinstance(spec, dict):
        return None
    from flexflip_cli.sentinel import SentinelMonitor, SentinelSpec  # (numpy: only for a run with one)

    try:
        conn = connect_readonly(Path(run) / "trials.sqlite")
        try:
            rows = conn.execute(
                "SELECT trial_index, success FROM trials WHERE sentinel = 1 AND outcome IN ('success', 'failure')"
                " ORDER BY trial_index"
            ).fetchall()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise InputError(f"cannot read the sentinel trials of {run}: {exc}") from None
    monitor = SentinelMonitor.replay(SentinelSpec.from_mapping(spec), [(int(i), bool(v)) for i, v in rows])
    return monitor.summary()


def snapshot(run: Path) -> tuple[Any, Any, dict[str, Any] | None]:
    """(progress, liveness, sentinel summary) of a run."""
    from flexflip_cli.analysis.status import read_status
    from flexflip_cli.run_state import judge_liveness

    st = read_status(run)
    live = judge_liveness(read_state_table(run), st.rig_s_per_trial)
    return st, live, sentinel_summary(run)


def directory_status(run: Path, *, watch: bool, interval_s: float, as_json: bool, max_updates: int = 0) -> None:
    """`flexflip status RUN_DIR`: print the state (once, or until a final state with `watch`,
    every `interval_s`, which the command has checked)."""
    from flexflip_cli.analysis.status import format_status

    updates = 0
    while True:
        try:
            st, live, sentinel = snapshot(run)
            decision = last_decision(run)
        except FlexflipError as exc:
            typer.echo(f"flexflip: error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        if as_json:
            typer.echo(json.dumps(run_status_json(st, live, sentinel, decision)))
        else:
            text = format_status(replace(st, status=live.describe()))
            if sentinel:
                from flexflip_cli.sentinel import format_summary

                text += f"\n{format_summary(sentinel)}"
            if decision:
                text += f"\n{design_line(decision)}"
            typer.echo(text)
        updates += 1
        if not watch or live.final or (max_updates and updates >= max_updates):
            return
        if not as_json:
            typer.echo("")
        time.sleep(interval_s)


# --- flexflip runs: every run in a folder, with its state -------------------------------------


def run_kind(manifest: dict[str, Any]) -> str:
    """`adaptive`, `trials` (validation trials at one configuration) or `grid`."""
    if manifest.get("adaptive"):
        return "adaptive"
    return "trials" if manifest.get("command") == "trials" else "grid"


def run_summary(run: Path) -> dict[str, Any]:
    """One run's line of `flexflip runs`: state, progress, kind, outcome source, heartbeat."""
    from flexflip_cli.analysis.journal import read_manifest
    from flexflip_cli.analysis.provenance import source_of_manifest

    try:
        manifest = read_manifest(run)
        st, live, _ = snapshot(run)
    except FlexflipError as exc:
        # One unreadable run does not hide the others: it is listed, with why.
        return {"run": str(run), "name": run.name, "label": "", "state": "unreadable", "state_text": str(exc),
                "planned": None, "done": None, "successes": None, "failures": None, "faults": None,
                "excluded": None, "kind": None, "source": None, "heartbeat_at": None}
    return {"run": str(run), "name": run.name, "label": st.label if st.label != run.name else "",
            "state": live.state, "state_text": live.describe(), "planned": st.planned, "done": st.done,
            "successes": st.successes, "failures": st.failures, "faults": st.faults, "excluded": st.excluded,
            "kind": run_kind(manifest), "source": source_of_manifest(manifest), "heartbeat_at": live.heartbeat_at or None}


def shared_run_summary(ref: Any) -> dict[str, Any]:
    """One shared run's line of `flexflip runs --store`: as a run directory's, the rigs for the heartbeat."""
    from flexflip_cli.analysis.provenance import source_of_manifest
    from flexflip_cli.stores.postgres import read_shared_manifest, read_shared_status

    st, manifest = read_shared_status(ref), read_shared_manifest(ref)
    seen = [r["last_seen_s"] for r in st["rigs"] if r["last_seen_s"] is not None]
    return {"run": ref.name, "name": ref.name, "label": st["label"], "state": st["state"], "state_text": st["state"],
            "planned": st["planned"], "done": st["done"], "successes": st["successes"], "failures": st["failures"],
            "faults": st["faults"], "excluded": st["excluded"], "kind": run_kind(manifest),
            "source": source_of_manifest(manifest), "heartbeat_at": None,
            "last_seen_s": min(seen) if seen else None, "rigs": len(st["rigs"])}


def find_runs(folder: Path) -> list[Path]:
    """The run directories in folder (folder itself, if it is one), by name."""
    if not folder.is_dir():
        raise InputError(f"{folder} is not a directory")
    if (folder / "trials.sqlite").is_file():
        return [folder]
    return sorted((p for p in folder.iterdir() if p.is_dir() and (p / "trials.sqlite").is_file()), key=lambda p: p.name)


def format_runs(rows: list[dict[str, Any]]) -> str:
    """The runs as an aligned table, one line each; the label last, as long as it is."""
    head = ("run", "state", "trials", "kind", "source", "heartbeat (UTC)", "label")
    lines = [head]
    for r in rows:
        trials = "–" if r["done"] is None else f"{r['done']}/{r['planned']}"
        beat = (r["heartbeat_at"] or "–")[:19].replace("T", " ")
        if r.get("last_seen_s") is not None:  # a shared run: its rigs' last word, as an age
            beat = f"{r['last_seen_s']:.0f} s ago ({r['rigs']} rig{'s' if r['rigs'] != 1 else ''})"
        lines.append((r["name"], r["state"], trials, r["kind"] or "–", r["source"] or "–", beat, r["label"]))
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) if i == 2 else c.ljust(w) for i, (c, w) in enumerate(zip(line, widths))).rstrip()
                     for line in lines)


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
