"""Live progress of a run, read from its journal without ever blocking the sweep writing it."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path

from flexflip_cli.analysis.journal import connect_readonly, read_manifest
from flexflip_cli.durations import hms
from flexflip_cli.errors import InputError
from flexflip_cli.exclusions import active_exclusions


@dataclass(frozen=True)
class RunStatus:
    """Progress of a run: counts of final trials, retried faults, rig time (s) and ETA (s)."""

    run_dir: Path
    label: str
    status: str
    planned: int
    done: int
    successes: int
    failures: int
    faults: int
    aborted: int
    excluded: int
    current_trial: int | None
    current_config: tuple[float, float, float] | None
    rig_time_s: float
    eta_s: float | None
    updated_at: str

    @property
    def counted(self) -> int:
        """Trials that count in success rates (success + failure)."""
        return self.successes + self.failures

    @property
    def rig_s_per_trial(self) -> float | None:
        """Rig time per finished trial so far, retries included (s)."""
        return self.rig_time_s / self.done if self.done else None


def _state(conn: sqlite3.Connection) -> dict[str, str]:
    return {row["key"]: row["value"] for row in conn.execute("SELECT key, value FROM state")}


def _int_or_none(text: str | None) -> int | None:
    try:
        return int(text) if text not in (None, "") else None
    except ValueError:
        return None


def read_status(run_dir: Path | str) -> RunStatus:
    """Read a run's progress in one read-only snapshot of its journal."""
    run_dir = Path(run_dir)
    db_path = run_dir / "trials.sqlite"
    if not db_path.is_file():
        raise InputError(f"{run_dir} is not a run directory (no trials.sqlite)")
    manifest = read_manifest(run_dir)
    try:
        conn = connect_readonly(db_path)
        try:
            # One read transaction: every count below comes from the same committed state, and in
            # WAL mode a reader never takes a lock the writer waits on.
            conn.execute("BEGIN")
            by_outcome = {row[0]: row[1] for row in conn.execute(
                "SELECT outcome, COUNT(*) FROM trials GROUP BY outcome")}
            excluded = active_exclusions(conn)
            if excluded:  # trials excluded after the fact count as excluded, not as recorded
                marks = ",".join("?" * len(excluded))
                for outcome, n in conn.execute(f"SELECT outcome, COUNT(*) FROM trials WHERE trial_index IN ({marks})"
                                               " GROUP BY outcome", list(excluded)):
                    by_outcome[outcome] -= n
                    by_outcome["excluded"] = by_outcome.get("excluded", 0) + n
            retried_faults = conn.execute(
                "SELECT COUNT(*) FROM attempts WHERE outcome = 'fault'").fetchone()[0]
            planned = conn.execute("SELECT COUNT(*) FROM plan").fetchone()[0]
            state = _state(conn)
            current = _int_or_none(state.get("current_trial"))
            config_row = None if current is None else conn.execute(
                "SELECT x_mm, z_mm, theta_deg FROM plan WHERE trial_index = ?",
                (current,)).fetchone()
            summed = conn.execute("SELECT COALESCE(SUM(duration_s), 0) FROM trials").fetchone()[0]
            conn.execute("COMMIT")
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise InputError(f"cannot read the journal {db_path}: {exc}") from None
    planned = planned or int(manifest.get("n_trials", 0) or 0)
    done = int(sum(by_outcome.values()))
    try:
        rig_time_s = float(state.get("rig_time_s", summed))
    except ValueError:
        rig_time_s = float(summed)
    remaining = max(planned - done, 0)
    eta_s = rig_time_s / done * remaining if done else None
    label = manifest.get("label")
    return RunStatus(
        run_dir=run_dir,
        label=str(label) if label else run_dir.name,
        status=state.get("status", "unknown"),
        planned=int(planned),
        done=done,
        successes=int(by_outcome.get("success", 0)),
        failures=int(by_outcome.get("failure", 0)),
        faults=int(retried_faults) + int(by_outcome.get("fault", 0)),
        aborted=int(by_outcome.get("aborted", 0)),
        excluded=int(by_outcome.get("excluded", 0)),
        current_trial=current,
        current_config=None if config_row is None else tuple(float(v) for v in config_row),
        rig_time_s=rig_time_s,
        eta_s=eta_s,
        updated_at=state.get("updated_at", ""),
    )


def format_duration(seconds: float | None) -> str:
    """Seconds as every command prints a duration (`H:MM:SS`, days in front); 'unknown' if unknown."""
    return hms(seconds, unknown="unknown")


def format_status(st: RunStatus) -> str:
    """A few lines for the terminal."""
    pct = 100.0 * st.done / st.planned if st.planned else 0.0
    rate = f"{100.0 * st.successes / st.counted:.1f} %" if st.counted else "–"
    if st.current_config is None:
        current = "none"
    else:
        x, z, t = st.current_config
        current = f"trial {st.current_trial}: x {x:g} mm, z {z:g} mm, θ {t:g}°"
    per_trial = st.rig_s_per_trial
    per = f" ({per_trial:.1f} s/trial)" if per_trial is not None else ""
    return "\n".join([
        f"run       {st.run_dir}  [{st.label}]  status: {st.status}  updated {st.updated_at}",
        f"progress  {st.done}/{st.planned} trials ({pct:.1f} %)",
        f"success   {st.successes}/{st.counted} counted ({rate})   faults {st.faults}   "
        f"aborted {st.aborted}   excluded {st.excluded}",
        f"current   {current}",
        f"rig time  {format_duration(st.rig_time_s)}{per}   ETA {format_duration(st.eta_s)}",
    ])
