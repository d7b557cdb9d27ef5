"""Planted-truth trial tables for the analysis tests (no rig, no simulator)."""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import special

PHASES = ("move", "localize", "fix", "flex", "judge", "reset")


@dataclass(frozen=True)
class PlantedBand:
    """Truth of a synthetic sweep: P = peak(x)·exp(−½((θ − a z − b)/w(x))²); mm and deg."""

    slope_deg_per_mm: float = -0.9
    intercept_deg: float = 120.5
    peak_logit: tuple[float, float, float] = (2.5, 0.0, -3.0)   # in u = (x − 60)/30
    log_width: tuple[float, float, float] = (float(np.log(1.6)), 0.0, -0.4)
    x_mm: tuple[float, ...] = (30, 40, 50, 60, 70, 80, 90)
    z_mm: tuple[float, ...] = tuple(float(z) for z in range(116, 136))
    theta_deg: tuple[float, ...] = tuple(float(t) for t in range(0, 13))
    repeats: int = 5

    def probability(self, x_mm: np.ndarray, z_mm: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
        """Planted success probability (0–1)."""
        u = (np.asarray(x_mm, float) - 60.0) / 30.0
        peak = special.expit(np.polynomial.polynomial.polyval(u, self.peak_logit))
        width = np.exp(np.polynomial.polynomial.polyval(u, self.log_width))
        r = np.asarray(theta_deg, float) - self.slope_deg_per_mm * np.asarray(z_mm, float) \
            - self.intercept_deg
        return peak * np.exp(-0.5 * (r / width) ** 2)


def make_band_trials(seed: int, truth: PlantedBand = PlantedBand(), *,
                     fault_fraction: float = 0.0) -> pd.DataFrame:
    """A full trials table (DESIGN.md columns) drawn from the planted band, in grid order.

    With the paper's law on θ 0–12°, the band's centre leaves the θ range for z < 121 mm, so the
    range is not symmetric about the band there.
    """
    rng = np.random.default_rng(seed)
    x, z, t = np.meshgrid(truth.x_mm, truth.z_mm, truth.theta_deg, indexing="ij")
    x, z, t = x.ravel(), z.ravel(), t.ravel()
    n_cfg = x.size
    config_index = np.repeat(np.arange(n_cfg), truth.repeats)
    repeat = np.tile(np.arange(truth.repeats), n_cfg)
    xs, zs, ts = x[config_index], z[config_index], t[config_index]
    success = (rng.random(xs.size) < truth.probability(xs, zs, ts)).astype(float)
    outcome = np.where(success == 1.0, "success", "failure").astype(object)
    fault = rng.random(xs.size) < fault_fraction
    outcome[fault] = "fault"
    success[fault] = np.nan
    failure_mode = np.where(outcome == "failure",
                            np.where(ts > truth.slope_deg_per_mm * zs + truth.intercept_deg,
                                     "tip_not_pocketed", "stuck_on_table"), "")
    start = pd.Timestamp("2024-05-01T08:00:00Z")
    duration = 20.0 + rng.random(xs.size)
    started = start + pd.to_timedelta(np.cumsum(duration) - duration, unit="s")
    phases = [json.dumps({p: round(float(v), 3) for p, v in zip(PHASES, row)})
              for row in rng.uniform([6, 1, 1, 2, 2, 6], [7, 2, 1.5, 2.5, 3, 7], (xs.size, 6))]
    return pd.DataFrame({
        "trial_index": np.arange(xs.size), "config_index": config_index, "repeat": repeat,
        "x_mm": xs, "z_mm": zs, "theta_deg": ts, "outcome": outcome,
        "failure_mode": failure_mode, "success": success,
        "started_at": started.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "duration_s": duration,
        "phase_s": phases,
    })


# --- A minimal run-store writer following the journal schema (the real store lives in store.py).

SCHEMA = """
CREATE TABLE IF NOT EXISTS plan(trial_index INTEGER PRIMARY KEY, config_index INTEGER,
    repeat INTEGER, x_mm REAL, z_mm REAL, theta_deg REAL);
CREATE TABLE IF NOT EXISTS trials(trial_index INTEGER PRIMARY KEY, config_index INTEGER,
    repeat INTEGER, x_mm REAL, z_mm REAL, theta_deg REAL, outcome TEXT, failure_mode TEXT,
    success REAL, reason TEXT, started_at TEXT, duration_s REAL, attempt INTEGER, phase_s TEXT,
    evidence TEXT);
CREATE TABLE IF NOT EXISTS attempts(id INTEGER PRIMARY KEY AUTOINCREMENT, trial_index INTEGER,
    attempt INTEGER, outcome TEXT, reason TEXT, started_at TEXT, duration_s REAL);
CREATE TABLE IF NOT EXISTS state(key TEXT PRIMARY KEY, value TEXT);
"""

TRIAL_COLUMNS = ("trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome",
                 "failure_mode", "success", "reason", "started_at", "duration_s", "attempt",
                 "phase_s", "evidence")


def manifest_for(df: pd.DataFrame, **extra: object) -> dict[str, object]:
    """A manifest.json body describing a sweep over df's grid."""
    def span(col: str) -> list[float]:
        v = np.unique(df[col])
        return [float(v[0]), float(v[-1]), float(np.diff(v).min()) if v.size > 1 else 1.0]
    body: dict[str, object] = {
        "format": 1, "created_at": "2024-05-01T08:00:00Z", "flexflip_version": "0.1.0",
        "host": "rig-pc", "seed": 0, "order": "random",
        "grid": {"x": span("x_mm"), "z": span("z_mm"), "theta": span("theta_deg"),
                 "repeats": int(df["repeat"].max()) + 1},
        "n_trials": int(len(df)), "dry_run": True,
        "profile": {"name": "mock", "timing": {"move": 6.5, "localize": 1.5, "fix": 1.2,
                                              "flex": 2.2, "judge": 2.5, "reset": 6.5}},
        "command": "flexflip sweep --profile mock --out run",
    }
    body.update(extra)
    return body


def _state(conn: sqlite3.Connection, **values: object) -> None:
    conn.executemany("INSERT OR REPLACE INTO state(key, value) VALUES (?, ?)",
                     [(k, str(v)) for k, v in values.items()])


def open_journal(db_path: Path) -> sqlite3.Connection:
    """Create (or open) a journal in WAL mode with the store's tables."""
    conn = sqlite3.connect(db_path, isolation_level=None, timeout=10.0)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.executescript(SCHEMA)
    return conn


def _trial_row(row: pd.Series) -> tuple[object, ...]:
    values = {c: row.get(c) for c in TRIAL_COLUMNS}
    values["attempt"] = 1
    values["reason"] = values["reason"] if isinstance(values["reason"], str) else ""
    values["evidence"] = "{}"
    out = []
    for c in TRIAL_COLUMNS:
        v = values[c]
        out.append(None if isinstance(v, float) and np.isnan(v) else
                   (v.item() if isinstance(v, np.generic) else v))
    return tuple(out)


def write_run(run_dir: Path, df: pd.DataFrame, *, done: int | None = None,
              status: str = "finished", **manifest: object) -> Path:
    """A complete run directory: manifest, plan of every row, the first `done` trials journaled."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "manifest.json").write_text(json.dumps(manifest_for(df, **manifest), indent=2))
    done = len(df) if done is None else done
    conn = open_journal(run_dir / "trials.sqlite")
    with conn:
        conn.execute("BEGIN")
        conn.executemany("INSERT INTO plan VALUES (?, ?, ?, ?, ?, ?)",
                         df[["trial_index", "config_index", "repeat", "x_mm", "z_mm",
                             "theta_deg"]].itertuples(index=False, name=None))
        conn.executemany(f"INSERT INTO trials({', '.join(TRIAL_COLUMNS)}) VALUES "
                         f"({', '.join('?' * len(TRIAL_COLUMNS))})",
                         [_trial_row(r) for _, r in df.head(done).iterrows()])
        _state(conn, status=status, current_trial=done if done < len(df) else "",
               rig_time_s=float(df["duration_s"].head(done).sum()),
               updated_at="2024-05-01T12:00:00Z")
        conn.execute("COMMIT")
    conn.close()
    return run_dir


def live_writer(db_path: str, n_trials: int, committed: Any, delay_s: float,
                committing: Any = None) -> None:
    """A sweep's journal writer in another process: one transaction per trial. `committed`
    counts the trials known committed; `committing`, if given, those that may be (it is raised
    just before each COMMIT), so a reader's count lies between the two."""
    conn = open_journal(Path(db_path))
    rng = np.random.default_rng(0)
    conn.execute("BEGIN")
    conn.executemany("INSERT INTO plan VALUES (?, ?, ?, ?, ?, ?)",
                     [(i, i // 5, i % 5, 50.0, 116.0 + (i // 5) % 20, float(i % 13))
                      for i in range(n_trials)])
    _state(conn, status="running", current_trial=0, rig_time_s=0.0, updated_at="start")
    conn.execute("COMMIT")
    rig_time_s = 0.0
    for i in range(n_trials):
        duration_s = 20.0 + (i % 7)
        outcome = "success" if rng.random() < 0.5 else "failure"
        conn.execute("BEGIN IMMEDIATE")
        if i % 10 == 3:
            conn.execute("INSERT INTO attempts(trial_index, attempt, outcome, reason, started_at,"
                         " duration_s) VALUES (?, 1, 'fault', 'tag lost', 'now', 5.0)", (i,))
            rig_time_s += 5.0
        rig_time_s += duration_s
        conn.execute(f"INSERT INTO trials({', '.join(TRIAL_COLUMNS)}) VALUES "
                     f"({', '.join('?' * len(TRIAL_COLUMNS))})",
                     (i, i // 5, i % 5, 50.0, 116.0 + (i // 5) % 20, float(i % 13), outcome,
                      "" if outcome == "success" else "stuck_on_table",
                      1.0 if outcome == "success" else 0.0, "", "now", duration_s, 1, "{}", "{}"))
        last = i == n_trials - 1
        _state(conn, status="finished" if last else "running",
               current_trial="" if last else i + 1, rig_time_s=rig_time_s, updated_at=str(i))
        if committing is not None:
            with committing.get_lock():
                committing.value = i + 1
        conn.execute("COMMIT")
        with committed.get_lock():
            committed.value = i + 1
        time.sleep(delay_s)
    conn.close()
