"""Trials excluded after the fact (a strip that slipped, a bumped camera), kept in the journal.

`flexflip exclude RUN --trial N --reason TEXT` appends a row to the journal's `exclusions` table
(written by stores.sqlite.exclude_trials)
(the trial, `exclude` or `include` for an undo, the reason, who and when); no trial row is ever
changed or deleted. Readers fold the table: a trial whose latest row is `exclude` is read with
outcome `excluded` (so success rates, fits, tables and reports leave it out, as they leave out
any trial that is not a success or a failure), its recorded outcome kept in `recorded_outcome`
and the reason in `exclusion_reason`. The write is one short transaction on the journal in WAL
mode, so it is safe beside a sweep that is writing the same run.
"""

from __future__ import annotations

import sqlite3
from typing import Any, Iterable

TABLE = "exclusions"
CREATE_TABLE = (f"CREATE TABLE IF NOT EXISTS {TABLE} (id INTEGER PRIMARY KEY AUTOINCREMENT,"
           " trial_index INTEGER NOT NULL, action TEXT NOT NULL CHECK (action IN ('exclude', 'include')),"
           " reason TEXT NOT NULL, who TEXT NOT NULL, at TEXT NOT NULL)")


def active_exclusions(conn: sqlite3.Connection) -> dict[int, dict[str, str]]:
    """{trial_index: {reason, who, at}} of the trials excluded now (latest row `exclude`);
    empty for a journal without the table (a run nobody excluded from)."""
    has = conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (TABLE,)).fetchone()
    if not has:
        return {}
    return fold_exclusions(conn.execute(f"SELECT trial_index, action, reason, who, at FROM {TABLE} ORDER BY id"))


def fold_exclusions(rows: Iterable[tuple]) -> dict[int, dict[str, str]]:
    """The exclusions in force after these (trial_index, action, reason, who, at) rows, in the
    order they were written (a run directory's journal or a shared store's table)."""
    active: dict[int, dict[str, str]] = {}
    for trial, action, reason, who, at in rows:
        if action == "exclude":
            active[int(trial)] = {"reason": reason, "who": who, "at": at}
        else:
            active.pop(int(trial), None)
    return active


def apply_exclusions(df: Any, exclusions: dict[int, dict[str, str]]) -> Any:
    """The trial frame as the analyses read it: excluded trials with outcome `excluded` and no
    success value, their recorded outcome and the reason in two more columns (only when a trial
    is excluded, so a run without exclusions reads as it always did)."""
    if not exclusions or df.empty:
        return df
    import numpy as np

    mask = df["trial_index"].isin(list(exclusions)).to_numpy()
    if not mask.any():
        return df
    df["recorded_outcome"] = df["outcome"].where(mask, None)
    df["exclusion_reason"] = df["trial_index"].map(lambda i: exclusions.get(int(i), {}).get("reason"))
    df["outcome"] = df["outcome"].astype(object).where(~mask, "excluded")
    df["success"] = df["success"].astype(float).where(~mask, np.nan)
    return df


def exclusion_note(df: Any) -> str | None:
    """`2 trials excluded after the fact (flexflip exclude), left out` for a frame with any."""
    if "recorded_outcome" not in df.columns:
        return None
    n = int(df["recorded_outcome"].notna().sum())
    if not n:
        return None
    return f"{n} trial{'s' if n != 1 else ''} excluded after the fact (flexflip exclude), left out"
