"""The run directory: `manifest.json` + `trials.sqlite`, a journal with one committed row per trial.

Tables of the journal (WAL mode, so readers never block the sweep):

- `plan`: every planned trial in run order (`trial_index` is the position in that order);
- `trials`: one final row per planned trial, written once and never updated;
- `attempts`: every attempt that did not give the final row (faults, aborted, crashed);
- `state`: `status`, `current_trial`, `rig_time_s`, `updated_at` (the heartbeat), `reason` (why
  the run ended), the owner (`owner_host`, `owner_pid`, `owner_started`), for live status readers;
- `batches`: an adaptive sweep's design decisions, one row per batch (`batch`, `n_trials_before`,
  `created_at`, `decision`: JSON with the configurations chosen, why, and the law with its 95 %
  intervals at that point). The `batch` column of `plan` and `trials` names the batch a trial
  belongs to (NULL in a grid sweep); a batch's plan rows and its decision commit together.

One commit per trial (one fsync on a real rig): a trial's row and the mark of the trial that
comes next in the run order (`current_trial`) are written in one transaction, so the journal
names the trial in progress at every moment and `begin_trial` of that next trial has nothing to
write. A process that dies during a trial is thus known on resume (the mark may also name a trial
that was about to start: it is run again either way).

A run is created in a sibling temporary directory (`.NAME.*.partial`, locked by its creator)
and renamed into place, so a failed start leaves nothing behind; an existing run is never
overwritten, and of several sweeps creating the same run at once exactly one wins. A partial
directory left by a creator that was killed is removed by the next creation beside it.
"""

from __future__ import annotations

import errno
import fcntl
import glob
import json
import math
import os
import platform
import re
import shutil
import socket
import sqlite3
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from flexflip_cli import __version__
from flexflip_cli.errors import FlexflipError, InputError, StorageError, StoreError
from flexflip_cli.files import atomic_outputs, storage_error
from flexflip_cli.grid import ORDERS, GridSpec, PlannedTrial
from flexflip_cli.run_state import this_process

if TYPE_CHECKING:
    import pandas as pd

FORMAT = "flexflip-run/1"
MANIFEST = "manifest.json"
JOURNAL = "trials.sqlite"
LOCK = ".lock"

TRIAL_COLUMNS = (
    "trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome", "failure_mode",
    "success", "reason", "started_at", "duration_s", "wall_s", "attempt", "tcp_x_mm", "tcp_y_mm",
    "tcp_z_mm", "p1_readback_mpa", "p2_readback_mpa", "phase_s", "evidence", "batch",
)  # fmt: skip

# Which rig ran the trial: filled in by the store, not by the runner. Runs made before these
# columns existed get them (empty) when they are next opened for writing.
RIG_COLUMNS = ("rig_profile", "rig_profile_hash", "rig_host")

_SCHEMA = """
CREATE TABLE plan (
    trial_index INTEGER PRIMARY KEY, config_index INTEGER NOT NULL, repeat INTEGER NOT NULL,
    x_mm REAL NOT NULL, z_mm REAL NOT NULL, theta_deg REAL NOT NULL, batch INTEGER,
    sentinel INTEGER DEFAULT 0 CHECK (sentinel IN (0, 1)));
CREATE TABLE trials (
    trial_index INTEGER PRIMARY KEY REFERENCES plan(trial_index),
    config_index INTEGER NOT NULL, repeat INTEGER NOT NULL,
    x_mm REAL NOT NULL, z_mm REAL NOT NULL, theta_deg REAL NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN ('success', 'failure', 'fault', 'excluded')),
    failure_mode TEXT, success INTEGER CHECK (success IN (0, 1)), reason TEXT,
    started_at TEXT NOT NULL, duration_s REAL, wall_s REAL, attempt INTEGER NOT NULL,
    tcp_x_mm REAL, tcp_y_mm REAL, tcp_z_mm REAL, p1_readback_mpa REAL, p2_readback_mpa REAL,
    phase_s TEXT, evidence TEXT, rig_profile TEXT, rig_profile_hash TEXT, rig_host TEXT,
    batch INTEGER,
    sentinel INTEGER DEFAULT 0 CHECK (sentinel IN (0, 1)));
CREATE TABLE attempts (
    id INTEGER PRIMARY KEY AUTOINCREMENT, trial_index INTEGER NOT NULL, attempt INTEGER NOT NULL,
    outcome TEXT NOT NULL, reason TEXT, started_at TEXT NOT NULL, duration_s REAL);
CREATE TABLE state (key TEXT PRIMARY KEY, value TEXT) WITHOUT ROWID;
CREATE TABLE batches (
    batch INTEGER PRIMARY KEY, n_trials_before INTEGER NOT NULL, created_at TEXT NOT NULL,
    decision TEXT NOT NULL);
"""


# The manifest fields that define the plan; their hash (with the plan table's rows) is recorded
# at creation, and a run whose manifest no longer matches it is not resumed.
PLAN_FIELDS = ("grid", "order", "seed", "n_trials")


def plan_digest(manifest: dict[str, Any], plan_rows: list[tuple]) -> str:
    """sha256 of the plan-defining manifest fields and every row of the plan table."""
    import hashlib

    ident = {k: manifest.get(k) for k in PLAN_FIELDS}
    h = hashlib.sha256(json.dumps(ident, sort_keys=True, separators=(",", ":")).encode())
    for row in plan_rows:
        h.update(repr(tuple(row)).encode())
    return h.hexdigest()


def journal_error(exc: sqlite3.Error, db: Path) -> FlexflipError:
    """A damaged journal is bad input (exit 2); a write the disk refused is a StorageError."""
    text = " ".join(str(exc).split())
    low = text.lower()
    if any(k in low for k in ("malformed", "not a database", "no such table", "encrypted", "corrupt")):
        return StoreError(f"{db} is damaged ({text}); its committed rows may be saved with `sqlite3 {db} .recover`")
    if "readonly" in low or "read-only" in low:
        return StorageError(f"cannot write {db}: the file or its directory is read-only")
    if "full" in low:
        return StorageError(f"cannot write {db}: the disk is full (committed trials are kept; free space, then --resume)")
    return StorageError(f"cannot write {db}: {text} (committed trials are kept)")


@lru_cache(maxsize=2)
def _utc_second(second: int) -> str:
    return datetime.fromtimestamp(second, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")


def utc_now() -> str:
    """Now in UTC, ISO 8601 to the millisecond (`2026-12-16T17:45:00.123+00:00`).

    Every trial stamps two of these; the date part is formatted once per second.
    """
    second, ns = divmod(time.time_ns(), 1_000_000_000)
    return f"{_utc_second(second)}.{ns // 1_000_000:03d}+00:00"


# Keys added to the profile after rigs had runs: left unset they leave the rig's hash as it was,
# so a rig's trials before and after the key existed read as one rig.
_HASHED_ONLY_WHEN_SET = (("arm", "payload_kg"), ("arm", "payload_cog_m"))


def profile_hash(profile_data: dict[str, Any]) -> str:
    """A short digest of a profile as loaded (defaults filled in): equal profiles, equal hash."""
    import hashlib

    data = profile_data
    for section, key in _HASHED_ONLY_WHEN_SET:
        if isinstance(data.get(section), dict) and data[section].get(key, 0) is None:
            data = {**data, section: {k: v for k, v in data[section].items() if k != key}}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RigIdentity:
    """The rig a trial ran on: its profile's name and hash, and the host that drove it."""

    profile: str
    profile_hash: str
    host: str

    @classmethod
    def of(cls, profile_data: dict[str, Any], host: str | None = None) -> RigIdentity:
        return cls(str(profile_data.get("name", "")), profile_hash(profile_data), host or socket.gethostname())

    def values(self) -> tuple[str, str, str]:
        return (self.profile, self.profile_hash, self.host)


# Evidence may hold numpy numbers; one encoder of each kind for every row (json.dumps builds a
# new one per call).
_EVIDENCE_JSON = json.JSONEncoder(default=float)
_PHASES_JSON = json.JSONEncoder()
# A flat object's JSON text is '{"KEY": VALUE, ...}': a %-template per tuple of keys, for
# `flat_json` (a sweep's trials share the few key tuples of their phase times and evidence).
_FLAT_TEMPLATES: dict[tuple[Any, ...], str | None] = {}
_FLOAT_ONLY = frozenset({float})


def flat_json(d: dict[str, Any], encoder: json.JSONEncoder = _PHASES_JSON) -> str:
    """`encoder.encode(d)` (an encoder with the default separators), at half the cost for what
    a trial row holds: an object of str keys and finite floats, whose JSON text is their repr,
    is filled into its keys' template; anything else is the encoder's."""
    keys = tuple(d)
    template = _FLAT_TEMPLATES.get(keys, "")
    if template == "" and len(_FLAT_TEMPLATES) < 256:
        plain = all(type(k) is str for k in keys)
        parts = (encoder.encode(k).replace("%", "%%") + ": %r" for k in keys)
        template = _FLAT_TEMPLATES[keys] = "{" + ", ".join(parts) + "}" if plain else None
    if template:
        values = tuple(d.values())
        if {*map(type, values)} == _FLOAT_ONLY and math.isfinite(sum(values)):
            return template % values
    return encoder.encode(d)


class TrialRow(NamedTuple):
    """The final record of one trial (a named tuple: a sweep makes one per trial, at a fifth of
    the cost of a frozen dataclass)."""

    trial: PlannedTrial
    outcome: str
    failure_mode: str | None
    reason: str | None
    started_at: str
    duration_s: float
    wall_s: float
    attempt: int
    tcp_mm: tuple[float, float, float] | None = None
    p1_readback_mpa: float | None = None
    p2_readback_mpa: float | None = None
    phase_s: dict[str, float] | None = None
    evidence: dict[str, Any] | None = None

    def values(self) -> tuple:
        t = self.trial
        outcome = self.outcome
        success = 1 if outcome == "success" else 0 if outcome == "failure" else None
        tcp = self.tcp_mm or (None, None, None)
        phase_s, evidence = self.phase_s, self.evidence
        return (
            t.trial_index, t.config_index, t.repeat, t.x_mm, t.z_mm, t.theta_deg, outcome,
            self.failure_mode, success, self.reason, self.started_at, self.duration_s, self.wall_s,
            self.attempt, *tcp, self.p1_readback_mpa, self.p2_readback_mpa,
            flat_json(phase_s, _PHASES_JSON) if phase_s is not None else None,
            flat_json(evidence, _EVIDENCE_JSON) if evidence is not None else None,
            t.batch,
        )  # fmt: skip


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"flexflip": __version__, "python": sys.version.split()[0]}
    for dist in ("numpy", "pandas", "scipy", "ur-rtde", "pyserial", "opencv-python-headless", "pupil-apriltags"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def full_manifest(manifest: dict[str, Any], n_trials: int) -> dict[str, Any]:
    """The manifest as stored: format, creation time, host and versions, then the caller's keys."""
    return {
        "format": FORMAT,
        "created_at": utc_now(),
        "flexflip_version": __version__,
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "versions": _versions(),
        "n_trials": n_trials,
        **manifest,
    }


def is_run(path: Path) -> bool:
    return (path / MANIFEST).is_file() and (path / JOURNAL).is_file()


class RunStore:
    """An open run: its manifest, its journal connection and the lock that makes it ours."""

    def __init__(self, path: Path, manifest: dict[str, Any], conn: sqlite3.Connection, lock_fd: int) -> None:
        self.path = path
        self.manifest = manifest
        self.conn = conn
        self._lock_fd = lock_fd
        # One commit per trial: the trial after each one in the run order, and the trial the
        # journal now marks as in progress.
        self._next_trial: dict[int, int] = {}
        self._marked: int | str | None = None
        self.rig = RigIdentity.of(manifest.get("profile") or {})
        self._rig_values = self.rig.values()
        self._tx = _Transaction(conn, path / JOURNAL)
        # The plan as the plan table holds it, when this process wrote all of it (create, then
        # append_batch): the sweep that follows a create does not read 9100 rows back.
        self._plan: list[PlannedTrial] | None = None

    # --- creating and opening -------------------------------------------------------------

    @classmethod
    def create(cls, path: Path, manifest: dict[str, Any], plan: list[PlannedTrial], *, sync: str = "full") -> RunStore:
        """Create a new run at `path` (which must not exist, or be an empty directory)."""
        path = Path(path)
        if path.exists():
            if is_run(path) or (path / MANIFEST).exists():
                raise StoreError(f"{path} already holds a run; use `flexflip sweep --resume {path}` to continue it")
            if not path.is_dir():
                raise StoreError(f"{path} exists and is not a directory")
            if any(path.iterdir()):
                raise StoreError(f"{path} exists and is not empty; choose a new --out")
        parent = path.resolve().parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            _remove_abandoned_partials(parent, path.name)
            tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{_creator_tag()}.", suffix=".partial", dir=parent))
        except OSError as exc:
            raise storage_error(exc, str(path)) from None
        lock_fd = -1
        conn = None
        try:
            # Held from now until the run is closed: the partial directory is visibly ours while
            # we build it, and the finished run is ours before anyone else can open it. Locked
            # before it takes its name, so no one can find the lock file and take it first.
            lock_fd = os.open(tmp / f"{LOCK}.new", os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.rename(tmp / f"{LOCK}.new", tmp / LOCK)
            full = full_manifest(manifest, len(plan))
            rows = [(t.trial_index, t.config_index, t.repeat, t.x_mm, t.z_mm, t.theta_deg) for t in plan]
            stored_plan = sorted((_as_stored(t) for t in plan), key=lambda t: t.trial_index)
            full["plan_sha256"] = plan_digest(full, rows)
            ident = json.dumps({k: full.get(k) for k in PLAN_FIELDS}, sort_keys=True)
            conn = sqlite3.connect(tmp / JOURNAL)
            conn.executescript("BEGIN;" + _SCHEMA)  # the schema, the plan and the state in one commit
            conn.executemany(_INSERT_PLAN, [_plan_values(t) for t in plan])
            conn.executemany(
                "INSERT INTO state VALUES (?, ?)",
                [("status", "created"), ("current_trial", ""), ("rig_time_s", "0"), ("updated_at", utc_now()),
                 ("plan_fields", ident), ("plan_sha256", full["plan_sha256"]), ("plan_rows", str(len(rows))),
                 *this_process().state_values().items()],
            )
            conn.commit()
            conn.close()
            conn = None
            _write_json_atomic(tmp / MANIFEST, full)
            try:
                os.rename(tmp, path)
            except OSError as exc:
                if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                    raise StoreError(f"{path} already holds a run (another sweep created it at the same time)") from None
                raise storage_error(exc, str(path)) from None
        except BaseException as exc:
            if conn is not None:
                conn.close()
            shutil.rmtree(tmp, ignore_errors=True)
            if lock_fd >= 0:
                os.close(lock_fd)
            if isinstance(exc, sqlite3.Error):
                raise StorageError(f"cannot create {path}: {exc} (nothing was written)") from None
            if isinstance(exc, OSError):
                raise storage_error(exc, str(path)) from None
            raise
        store = cls._open_locked(path, lock_fd, sync, created=True)
        store._plan = stored_plan
        return store

    @classmethod
    def open(cls, path: Path, *, sync: str = "full") -> RunStore:
        """Open an existing run for writing, taking its lock (one sweep per run at a time)."""
        path = Path(path)
        read_manifest(path)
        try:
            fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise storage_error(exc, f"{path} (to continue the run)") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreError(f"{path} is in use by another sweep") from None
        return cls._open_locked(path, fd, sync)

    @classmethod
    def _open_locked(cls, path: Path, fd: int, sync: str, *, created: bool = False) -> RunStore:
        conn = None
        try:
            manifest = read_manifest(path)
            validate_manifest(manifest, path / MANIFEST)
            conn = sqlite3.connect(path / JOURNAL, isolation_level=None)
            check_journal(conn, path / JOURNAL)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(f"PRAGMA synchronous={'FULL' if sync == 'full' else 'NORMAL'}")
            _add_rig_columns(conn)
            _add_batch_columns(conn)
            _add_sentinel_columns(conn)
            store = cls(path, manifest, conn, fd)
            if not created:  # a run just created under our lock has the plan it was created with
                store._check_plan_identity()
        except BaseException as exc:
            if conn is not None:
                conn.close()
            os.close(fd)
            if isinstance(exc, sqlite3.Error):
                raise journal_error(exc, path / JOURNAL) from None
            raise
        return store

    def _check_plan_identity(self) -> None:
        """Refuse a run whose manifest no longer matches the plan it was created with."""
        state = self.state()
        recorded = self.manifest.get("plan_sha256")
        created_digest = state.get("plan_sha256")
        if recorded is None and created_digest is None:
            return  # a run from before the hash was recorded: nothing to compare
        # The rows planned at creation (an adaptive sweep appends batches after them).
        n_rows = int(state.get("plan_rows") or self.manifest.get("n_trials") or 0)
        rows = self.conn.execute(
            "SELECT trial_index, config_index, repeat, x_mm, z_mm, theta_deg FROM plan WHERE trial_index < ?"
            " ORDER BY trial_index", (n_rows,)).fetchall()
        now = plan_digest(self.manifest, rows)
        expected = created_digest or recorded
        if now == expected and recorded in (None, expected):
            return
        try:
            created = json.loads(state.get("plan_fields") or "{}")
        except json.JSONDecodeError:
            created = {}
        changed = [f"{k} {json.dumps(created[k])} → {json.dumps(self.manifest.get(k))}"
                   for k in PLAN_FIELDS if k in created and created[k] != self.manifest.get(k)]
        if not changed:
            changed = ["plan_sha256 edited" if now == expected else "the journal's plan table changed"]
        raise StoreError(f"{self.path / MANIFEST} no longer matches the plan this run was created with "
                         f"({'; '.join(changed)}); refusing to resume: undo the edit or start a new run")

    def close(self) -> None:
        self.conn.close()
        os.close(self._lock_fd)

    # --- reading ----------------------------------------------------------------------------

    def plan(self) -> list[PlannedTrial]:
        if self._plan is not None:
            return list(self._plan)
        rows = self._query(
            "SELECT trial_index, config_index, repeat, x_mm, z_mm, theta_deg, batch, COALESCE(sentinel, 0) FROM plan"
            " ORDER BY trial_index")
        return [PlannedTrial(int(r[0]), int(r[1]), int(r[2]), r[3], r[4], r[5], r[6], sentinel=bool(r[7])) for r in rows]

    def judged_trials(self) -> list[tuple[float, float, float, int]]:
        """(x_mm, z_mm, theta_deg, success) of every success/failure trial but the sentinel's, in run order."""
        return self.conn.execute(
            "SELECT x_mm, z_mm, theta_deg, success FROM trials WHERE success IS NOT NULL AND COALESCE(sentinel, 0) = 0"
            " ORDER BY trial_index"
        ).fetchall()

    def batches(self) -> list[dict[str, Any]]:
        """The adaptive design's decisions, in batch order (empty for a grid sweep)."""
        rows = self.conn.execute("SELECT decision FROM batches ORDER BY batch").fetchall()
        return [json.loads(r[0]) for r in rows]

    def sentinel_history(self) -> list[tuple[int, bool]]:
        """(trial_index, success) of every judged sentinel trial, in run order."""
        rows = self.conn.execute(
            "SELECT trial_index, success FROM trials WHERE sentinel = 1 AND outcome IN ('success', 'failure')"
            " ORDER BY trial_index"
        ).fetchall()
        return [(int(i), bool(s)) for i, s in rows]

    def done_indices(self) -> set[int]:
        return {r[0] for r in self._query("SELECT trial_index FROM trials")}

    def state(self) -> dict[str, str]:
        return dict(self._query("SELECT key, value FROM state"))

    def counts(self) -> dict[str, int]:
        return dict(self._query("SELECT outcome, COUNT(*) FROM trials GROUP BY outcome"))

    def _query(self, sql: str) -> list[tuple]:
        try:
            return self.conn.execute(sql).fetchall()
        except sqlite3.Error as exc:
            raise journal_error(exc, self.path / JOURNAL) from None

    def remaining_trials(self, plan: list[PlannedTrial], done: set[int]) -> list[PlannedTrial]:
        """The trials this sweep still has to run, in run order (a shared store claims them one by one)."""
        remaining = [t for t in plan if t.trial_index not in done]
        self._next_trial = {a.trial_index: b.trial_index for a, b in zip(remaining, remaining[1:])}
        return remaining

    def fault_attempts(self) -> dict[int, int]:
        """Faulted attempts so far per trial index (the retry count goes on across resumes)."""
        rows = self.conn.execute(
            "SELECT trial_index, COUNT(*) FROM attempts WHERE outcome = 'fault' GROUP BY trial_index"
        ).fetchall()
        return {int(i): int(n) for i, n in rows}

    # --- writing (each call is one committed transaction) ------------------------------------

    def _set_state(self, **values: Any) -> None:
        values["updated_at"] = utc_now()
        pairs = [x for k, v in values.items() for x in (k, str(v))]
        self.conn.execute(f"INSERT OR REPLACE INTO state VALUES {', '.join(['(?, ?)'] * len(values))}", pairs)

    def begin_trial(self, trial_index: int, rig_time_s: float) -> None:
        """Mark a trial as in progress, so a crash during it is known on resume; already done if
        the commit of the trial before it marked this one."""
        if trial_index == self._marked:
            return
        with self._transaction():
            self._set_state(current_trial=trial_index, rig_time_s=f"{rig_time_s:.3f}", status="running")
        self._marked = trial_index

    def record_trial(self, row: TrialRow, rig_time_s: float) -> None:
        """Commit a trial's final row and, in the same transaction, mark the trial after it in
        the run order (from `remaining_trials`) as the one now in progress."""
        following = self._next_trial.get(row.trial.trial_index)
        values = row.values() + self._rig_values + (int(row.trial.sentinel),)
        with self._tx:
            self.conn.execute(_INSERT_TRIAL, values)
            self.conn.execute(_MARK, ("" if following is None else str(following), f"{rig_time_s:.3f}", utc_now()))
        self._marked = following

    def record_attempt(
        self, trial_index: int, attempt: int, outcome: str, reason: str, started_at: str, duration_s: float
    ) -> None:
        with self._transaction():
            self.conn.execute(
                "INSERT INTO attempts (trial_index, attempt, outcome, reason, started_at, duration_s)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (trial_index, attempt, outcome, reason, started_at, duration_s),
            )

    def append_batch(self, number: int, trials: list[PlannedTrial], decision: dict[str, Any]) -> bool:
        """Append one batch's trials to the plan together with its design decision, in one commit;
        False, and nothing written, if the journal already holds a batch of that number."""
        n_before = self.conn.execute("SELECT COUNT(*) FROM plan").fetchone()[0]
        with self._transaction():
            if self.conn.execute("SELECT 1 FROM batches WHERE batch = ?", (number,)).fetchone():
                return False
            self.conn.executemany(_INSERT_PLAN, [_plan_values(t) for t in trials])
            self.conn.execute(
                "INSERT INTO batches (batch, n_trials_before, created_at, decision) VALUES (?, ?, ?, ?)",
                (number, n_before, utc_now(), json.dumps(decision, default=float)),
            )
        if self._plan is not None:
            self._plan.extend(_as_stored(t) for t in trials)
        # The batch runs in plan order: each commit marks the trial after it, as for planned trials.
        self._next_trial.update({a.trial_index: b.trial_index for a, b in zip(trials, trials[1:])})
        return True

    def read_trials(self) -> pd.DataFrame:
        """The trial rows as the analyses read them (`read_trials`)."""
        return read_trials(self.path)

    def heartbeat(self, rig_time_s: float) -> None:
        """Say the sweep is alive (`updated_at`, what `status` judges liveness by) with its rig time."""
        with self._transaction():
            self._set_state(rig_time_s=f"{rig_time_s:.3f}")

    def set_status(self, status: str, **extra: Any) -> None:
        with self._transaction():
            self._set_state(status=status, **extra)
        if "current_trial" in extra:
            self._marked = extra["current_trial"] if extra["current_trial"] != "" else None

    def _transaction(self) -> _Transaction:
        return self._tx


# The state a trial's commit writes: the trial now in progress, the rig time, the heartbeat.
# (An upsert: cheaper in SQLite than INSERT OR REPLACE, which deletes each row and inserts it again.)
_MARK = (
    "INSERT INTO state VALUES ('current_trial', ?), ('rig_time_s', ?), ('updated_at', ?)"
    " ON CONFLICT (key) DO UPDATE SET value = excluded.value"
)


# A sentinel trial (sentinel.py) is flagged in the SQLite journal; the fits leave it out.
_INSERT_TRIAL = (
    f"INSERT INTO trials ({', '.join(TRIAL_COLUMNS + RIG_COLUMNS)}, sentinel)"
    f" VALUES ({', '.join('?' * (len(TRIAL_COLUMNS + RIG_COLUMNS) + 1))})"
)


def _add_rig_columns(conn: sqlite3.Connection) -> None:
    """Give a journal written before rig identity existed its (empty) rig columns."""
    have = {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    for column in RIG_COLUMNS:
        if column not in have:
            conn.execute(f"ALTER TABLE trials ADD COLUMN {column} TEXT")


_INSERT_PLAN = (
    "INSERT INTO plan (trial_index, config_index, repeat, x_mm, z_mm, theta_deg, batch, sentinel)"
    " VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
)


def _plan_values(t: PlannedTrial) -> tuple:
    return (t.trial_index, t.config_index, t.repeat, t.x_mm, t.z_mm, t.theta_deg, t.batch, int(t.sentinel))


def _as_stored(t: PlannedTrial) -> PlannedTrial:
    """`t` as `RunStore.plan` reads it back from the plan table (ints, floats, a bool)."""
    if (type(t.trial_index) is int and type(t.config_index) is int and type(t.repeat) is int
            and type(t.x_mm) is float and type(t.z_mm) is float and type(t.theta_deg) is float
            and (t.batch is None or type(t.batch) is int) and type(t.sentinel) is bool):
        return t
    return PlannedTrial(int(t.trial_index), int(t.config_index), int(t.repeat), float(t.x_mm), float(t.z_mm),
                        float(t.theta_deg), None if t.batch is None else int(t.batch), sentinel=bool(t.sentinel))


def _add_batch_columns(conn: sqlite3.Connection) -> None:
    """A run made before batches existed gets the (empty) batch columns and table on open."""
    for table in ("plan", "trials"):
        columns = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
        if "batch" not in columns:
            conn.execute(f"ALTER TABLE {table} ADD COLUMN batch INTEGER")
    conn.execute(
        "CREATE TABLE IF NOT EXISTS batches (batch INTEGER PRIMARY KEY, n_trials_before INTEGER NOT NULL,"
        " created_at TEXT NOT NULL, decision TEXT NOT NULL)"
    )


def _add_sentinel_columns(conn: sqlite3.Connection) -> None:
    """Give a journal written before the sentinel existed its `sentinel` flags (all 0)."""
    for table in ("plan", "trials"):
        have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
        if "sentinel" not in have:
            conn.execute(f"ALTER TABLE {table} ADD COLUMN sentinel INTEGER DEFAULT 0")


class _Transaction:
    """One committed transaction; a write the disk refuses (full, I/O, read-only) is rolled back
    and raised as one clear error, the rows committed before it untouched."""

    def __init__(self, conn: sqlite3.Connection, db: Path) -> None:
        self.conn = conn
        self.db = db

    def __enter__(self) -> None:
        try:
            self.conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            raise journal_error(exc, self.db) from None

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.conn.execute("COMMIT")  # a cached statement (commit() prepares one each time)
                return
            except sqlite3.Error as commit_exc:
                exc = commit_exc
        try:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
        except sqlite3.Error:
            pass  # the transaction is gone with the failed write; nothing was committed
        if isinstance(exc, sqlite3.Error):
            raise journal_error(exc, self.db) from None


def _creator_tag() -> str:
    """`HOST-PID-START` (start in centiseconds since the epoch): a partial directory's name says
    who is creating it from the instant it exists, before any lock is taken in it."""
    from flexflip_cli.run_state import this_process

    me = this_process()
    return f"{_host_tag(me.host)}-{me.pid}-{round(me.started * 100)}"


def _host_tag(host: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", host)[:32]  # a file name's characters, and short


def _partial_creator_gone(partial: Path, name: str) -> bool | None:
    """Whether the creator its name records has gone (dead, a zombie, or its pid reused); None if
    that cannot be told here: another host's, or a name without the tag (an older flexflip)."""
    from flexflip_cli.run_state import Owner, owner_alive, this_process

    middle = partial.name[len(name) + 2 : -len(".partial")]
    m = re.fullmatch(r"(?P<host>.+)-(?P<pid>\d+)-(?P<started>\d+)\.\w+", middle)
    if m is None:
        return None
    me = this_process()
    if m["host"] != _host_tag(me.host):
        return None
    return not owner_alive(Owner(me.host, int(m["pid"]), int(m["started"]) / 100))


def _remove_abandoned_partials(parent: Path, name: str, min_age_s: float = 60.0) -> None:
    """Remove `.NAME.*.partial` directories beside a new run whose creator is gone.

    A creator holds the lock file in its partial directory until it is renamed into place, so a
    lock we can take means the creator was killed. Before the lock is in place, the directory's
    name tells (its creator's host, pid and start time): one whose creator is gone is removed,
    one whose creator lives is kept. One that says neither (another host's, or made by an older
    flexflip) must be older than `min_age_s`.
    """
    import time

    for partial in parent.glob(f".{glob.escape(name)}.*.partial"):
        if not partial.is_dir() or partial.is_symlink():
            continue
        try:
            fd = os.open(partial / LOCK, os.O_RDWR)
        except FileNotFoundError:
            gone = _partial_creator_gone(partial, name)
            try:
                if gone or (gone is None and time.time() - partial.stat().st_mtime > min_age_s):
                    shutil.rmtree(partial, ignore_errors=True)
            except OSError:
                pass
            continue
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # its creator is still at work
        try:
            shutil.rmtree(partial, ignore_errors=True)
        finally:
            os.close(fd)


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=str)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_manifest(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise StoreError(f"run directory not found: {path}")
    if not path.is_dir():
        raise StoreError(f"not a run directory: {path}")
    if not is_run(path):
        raise StoreError(f"{path} is not a flexflip run (no {MANIFEST} and {JOURNAL})")
    where = path / MANIFEST
    try:
        manifest = json.loads((where).read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise StoreError(f"{where}: unreadable manifest: not UTF-8 text") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise StoreError(f"{where}: unreadable manifest: {exc}") from None
    if not isinstance(manifest, dict):
        raise StoreError(f"{where}: unreadable manifest: a JSON {type(manifest).__name__}, not an object")
    if manifest.get("format") != FORMAT:
        raise StoreError(f"{path}: unknown run format {manifest.get('format')!r}")
    return manifest


def validate_manifest(manifest: dict[str, Any], where: Path) -> None:
    """What resuming relies on: each field present and of its type (StoreError names it)."""

    def bad(key: str, what: str) -> StoreError:
        value = manifest.get(key, None)
        got = "missing" if key not in manifest else f"got {json.dumps(value)[:60]}"
        return StoreError(f"{where}: field {key!r} must be {what} ({got})")

    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if not isinstance(manifest.get("profile"), dict):
        raise bad("profile", "the profile as a JSON object")
    if not isinstance(manifest.get("grid"), dict):
        raise bad("grid", "an object with x, z, theta, repeats")
    try:
        GridSpec.from_mapping(manifest["grid"], where="grid")
    except FlexflipError as exc:
        raise StoreError(f"{where}: field 'grid': {exc}") from None
    if manifest.get("order") not in (*ORDERS, "adaptive"):
        raise bad("order", f"one of {', '.join(ORDERS)}, adaptive")
    if not (is_int(manifest.get("seed")) and manifest["seed"] >= 0):
        raise bad("seed", "an integer >= 0")
    if not (is_int(manifest.get("n_trials")) and manifest["n_trials"] >= 0):
        raise bad("n_trials", "an integer >= 0")
    for key, kind, what in (("dry_run", bool, "true or false"), ("label", str, "a string"),
                            ("command", str, "a string"), ("plan_sha256", str, "a string")):
        if key in manifest and not isinstance(manifest[key], kind):
            raise bad(key, what)


def check_journal(conn: sqlite3.Connection, db: Path) -> None:
    """A damaged journal (truncated, overwritten pages, not SQLite) is refused before any write."""
    try:
        problems = [r[0] for r in conn.execute("PRAGMA quick_check").fetchall()]
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.Error as exc:
        raise journal_error(exc, db) from None
    if problems != ["ok"]:
        first = " ".join(" ".join(problems).replace("*** in database main ***", "").split())
        first = first if len(first) <= 100 else first[:97] + "..."
        raise StoreError(f"{db} is damaged ({first}); its committed rows may be saved with `sqlite3 {db} .recover`")
    missing = {"plan", "trials", "attempts", "state"} - tables
    if missing:
        raise StoreError(f"{db} is damaged (no {', '.join(sorted(missing))} table)")


def _read_table(path: Path, query: str, *, exclusions: bool = False) -> pd.DataFrame:
    """One query of a run's journal, read-only, so a sweep writing it is never disturbed; with
    `exclusions`, the trials as `flexflip exclude` left them (exclusions.apply_exclusions)."""
    import pandas as pd

    from flexflip_cli.analysis.journal import connect_readonly
    from flexflip_cli.exclusions import active_exclusions, apply_exclusions

    read_manifest(path)
    db = Path(path) / JOURNAL
    try:
        conn = connect_readonly(db)
    except sqlite3.Error as exc:
        raise journal_error(exc, db) from None
    try:
        check_journal(conn, db)
        if not exclusions:
            return pd.read_sql_query(query, conn)
        conn.execute("BEGIN")
        return apply_exclusions(pd.read_sql_query(query, conn), active_exclusions(conn))
    except (sqlite3.Error, pd.errors.DatabaseError) as exc:
        raise StoreError(f"{db} is damaged or unreadable ({exc})") from None
    finally:
        conn.close()


# How long an exclusion waits for a sweep's commit to end (s): a commit takes milliseconds.
EXCLUDE_BUSY_TIMEOUT_S = 30.0


def exclude_trials(run_dir: Path, trials: list[int], reason: str, *, undo: bool = False) -> dict[int, dict[str, str]]:
    """Exclude (or, with undo, include again) these trials of a run directory in one commit;
    returns the exclusions now in force. Bad input (no such trial, not run yet, excluded twice,
    an undo of a trial not excluded) is an InputError and writes nothing."""
    import getpass

    from flexflip_cli.exclusions import CREATE_TABLE, active_exclusions

    run_dir = Path(run_dir)
    read_manifest(run_dir)
    if not undo and not reason.strip():
        raise InputError("--reason: say why the trial is excluded (it is kept in the journal)")
    if len(set(trials)) != len(trials):
        raise InputError("--trial: a trial is given twice")
    try:
        who = f"{getpass.getuser()}@{socket.gethostname()}"
    except (KeyError, OSError):
        who = f"uid {os.getuid()}@{socket.gethostname()}"
    try:
        conn = sqlite3.connect(run_dir / JOURNAL, timeout=EXCLUDE_BUSY_TIMEOUT_S, isolation_level=None)
    except sqlite3.Error as exc:
        raise StoreError(f"cannot open the journal of {run_dir}: {exc}") from None
    try:
        conn.execute("BEGIN IMMEDIATE")  # waits out a sweep's commit; nothing between check and write
        try:
            conn.execute(CREATE_TABLE)
            active = active_exclusions(conn)
            planned = conn.execute("SELECT COUNT(*) FROM plan").fetchone()[0]
            done = {int(r[0]) for r in conn.execute(
                f"SELECT trial_index FROM trials WHERE trial_index IN ({','.join('?' * len(trials))})", trials)}
            for trial in trials:
                if not 0 <= trial < planned:
                    raise InputError(f"--trial {trial}: the run has trials 0 to {planned - 1}")
                if trial not in done:
                    raise InputError(f"--trial {trial}: not run yet (nothing to exclude)")
                if undo and trial not in active:
                    raise InputError(f"--trial {trial}: not excluded (nothing to undo)")
                if not undo and trial in active:
                    raise InputError(f"--trial {trial}: already excluded ({active[trial]['reason']}); "
                                     "--undo first to change the reason")
            at = utc_now()
            conn.executemany("INSERT INTO exclusions (trial_index, action, reason, who, at) VALUES (?, ?, ?, ?, ?)",
                             [(t, "include" if undo else "exclude", reason, who, at) for t in trials])
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return active_exclusions(conn)
    except sqlite3.Error as exc:
        if isinstance(exc, sqlite3.OperationalError) and "locked" in str(exc):
            raise StoreError(f"{run_dir}: the journal stayed locked for {EXCLUDE_BUSY_TIMEOUT_S:g} s; try again") from None
        raise storage_error(OSError(str(exc)), f"the journal of {run_dir}") from None
    finally:
        conn.close()


def read_trials(path: Path) -> pd.DataFrame:
    """The final trial rows of a run, in run order, as `flexflip exclude` left them."""
    return _read_table(path, "SELECT * FROM trials ORDER BY trial_index", exclusions=True)


def read_trials_with_source(path: Path) -> pd.DataFrame:
    """The trial rows with the run's `outcome_source` on every row, so an exported table cannot
    lose where its outcomes came from (a synthetic table read as a measurement)."""
    from flexflip_cli.analysis.provenance import source_of_manifest

    df = read_trials(path)
    df.insert(len(df.columns), "outcome_source", source_of_manifest(read_manifest(path)))
    return df


def read_attempts(path: Path) -> pd.DataFrame:
    """Every attempt that did not give a trial's final row (faults, aborted), in order."""
    return _read_table(path, "SELECT * FROM attempts ORDER BY id")


def read_batches(path: Path) -> list[dict[str, Any]]:
    """An adaptive run's design decisions in batch order (empty for a grid sweep, an older run, or
    anything that is not a run's journal); a shared run (`SharedRun`) reads its own from the store."""
    from flexflip_cli.analysis.journal import _is_shared, connect_readonly

    if _is_shared(path):
        return path.read_batches()

    if not (Path(path) / JOURNAL).is_file():
        return []
    conn = connect_readonly(Path(path) / JOURNAL)
    try:
        rows = conn.execute("SELECT decision FROM batches ORDER BY batch").fetchall()
    except sqlite3.OperationalError:
        return []
    finally:
        conn.close()
    return [json.loads(r[0]) for r in rows]


def export_run(path: Path, csv: Path | None = None, parquet: Path | None = None) -> list[Path]:
    """Write the trial table as CSV and/or Parquet (Parquet needs pyarrow); both or neither."""
    for target in (csv, parquet):
        if target is None:
            continue
        target = Path(target)
        if target.is_dir():
            raise StoreError(f"{target} is a directory; give a file name")
        if target.exists():
            raise StoreError(f"{target} already exists; not overwriting it")
        if not target.resolve().parent.is_dir():
            raise StoreError(f"{target}: directory {target.parent} does not exist")
    if parquet is not None:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise StoreError("Parquet export needs pyarrow (pip install pyarrow)") from None
    df = read_trials_with_source(path)
    written = []
    jobs = [(Path(t), w) for t, w in ((csv, lambda p: df.to_csv(p, index=False)),
                                      (parquet, lambda p: df.to_parquet(p, index=False))) if t is not None]
    with atomic_outputs(*(t for t, _ in jobs)) as temps:
        for tmp, (target, write) in zip(temps, jobs):
            write(tmp)
            written.append(target)
    return written


