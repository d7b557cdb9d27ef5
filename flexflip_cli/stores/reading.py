"""What the read-only commands (`status`, `runs`, `fit --plot`, `report`, `table`, `export`)
show of a run, wherever it lives: a run directory or a shared run. The functions at the top read
a run directory's journal; the ones at the end are the one place that tells the two kinds apart,
so the commands never ask which they have.
"""

from __future__ import annotations

import json
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator

from flexflip_cli.errors import FlexflipError, InputError
from flexflip_cli.stores import is_shared


# --- a run directory ---------------------------------------------------------------------------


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


def directory_report(run: Path) -> StatusReport:
    """`flexflip status RUN_DIR` once: the JSON object, the text, and whether the state is final."""
    from flexflip_cli.analysis.status import format_status

    st, live, sentinel = snapshot(run)
    decision = last_decision(run)
    text = format_status(replace(st, status=live.describe()))
    if sentinel:
        from flexflip_cli.sentinel import format_summary

        text += f"\n{format_summary(sentinel)}"
    if decision:
        text += f"\n{design_line(decision)}"
    return StatusReport(run_status_json(st, live, sentinel, decision), text, live.final)


# --- a shared run ------------------------------------------------------------------------------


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


def shared_status_report(ref: Any) -> StatusReport:
    """`flexflip status --store URL --run NAME` once (stores/postgres.py reads it)."""
    from flexflip_cli.stores.postgres import format_shared_status, read_shared_status

    st = read_shared_status(ref)
    return StatusReport(st, format_shared_status(st), st["state"] != "running")


# --- wherever the run lives ---------------------------------------------------------------------


@dataclass(frozen=True)
class StatusReport:
    """One look at a run: `status --json`'s object, the text for a person, and whether the run
    has reached a final state (`status --watch` stops there)."""

    doc: dict[str, Any]
    text: str
    final: bool


def status_report(where: Any) -> StatusReport:
    """A run directory's or a shared run's status, read once."""
    if is_shared(where):
        return shared_status_report(where)
    return directory_report(Path(where))


def is_run(source: Any) -> bool:
    """A run (a run directory or a shared run), rather than a CSV of trials."""
    return is_shared(source) or Path(source).is_dir()


def run_name(source: Any) -> str:
    """The run's name as messages give it: the shared run's name, or the path as given."""
    return source.name if is_shared(source) else str(source)


def run_label(source: Any, manifest: dict[str, Any]) -> str:
    """The run's label (its manifest's), else its name (a CSV's: its file name without suffix)."""
    if manifest.get("label"):
        return str(manifest["label"])
    if is_shared(source) or Path(source).is_dir():
        return source.name
    return Path(source).stem


@contextmanager
def local_copy(source: Any) -> Iterator[Path]:
    """A run directory for `source`: itself, or a shared run pulled into a temporary one."""
    if not is_shared(source):
        yield Path(source)
        return
    import tempfile

    from flexflip_cli.stores.postgres import pull_run

    with tempfile.TemporaryDirectory(prefix="flexflip-pull-") as tmp:
        yield pull_run(source, Path(tmp) / source.name.replace("/", "_"))


def run_summaries(folder: Path | None, store_url: str | None) -> tuple[list[dict[str, Any]], str]:
    """`flexflip runs`: one summary per run of a folder of run directories, or of a shared store;
    and the place as messages name it."""
    if store_url is not None:
        from flexflip_cli.stores.postgres import SharedRun, check_url, list_shared_runs, redact

        url = check_url(store_url)
        return [shared_run_summary(SharedRun(url, name)) for name in list_shared_runs(url)], redact(url)
    folder = folder if folder is not None else Path("runs")
    return [run_summary(run) for run in find_runs(folder)], str(folder)
