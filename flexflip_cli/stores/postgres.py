"""A shared run on PostgreSQL: the run store's interface, for several rigs working one sweep.

`SharedRunStore` offers what the runner uses of `store.RunStore` (plan, done indices, counts,
state, begin / record trial, record attempt, status, close), so the runner does not know where
its journal lives. What is different is how a worker gets its next trial: `remaining_trials`
claims one planned row at a time with `SELECT … FOR UPDATE SKIP LOCKED LIMIT 1` in a short
transaction and holds it under a lease (owner, expires_at) that a heartbeat thread renews.

Guarantees, each enforced by the database rather than by the workers agreeing:

- exactly one committed row per planned trial: `flexflip_trials` has the primary key
  (run, trial_index), and the row is inserted in the same transaction that releases the claim,
  guarded by `owner = this worker` — a worker whose lease was taken over cannot commit;
- a lease not renewed for `lease_s` returns its trial to the queue, and the abandoned attempt is
  recorded as `aborted` with the reason, by whichever worker next claims;
- lease times are the server's clock (`now()`), so rigs on different hosts need not agree on time.

Tables (prefixed `flexflip_` so a lab can keep them in a database it uses for other things):
`runs` (name, manifest, design_open), `plan` (the queue: planned trials with their batch
number, claim state, owner and lease), `trials`, `attempts`, `workers` (one row per worker
process: rig identity, status, heartbeat).

psycopg (the `postgres` extra) is imported only when a shared store is used.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable, Iterator
from urllib.parse import urlsplit

from flexflip_cli.errors import ClaimLost, InputError, StoreError, StoreUnavailable
from flexflip_cli.grid import PlannedTrial
from flexflip_cli.stores.sqlite import RIG_COLUMNS, TRIAL_COLUMNS, RigIdentity, TrialRow

CONNECT_TIMEOUT_S = 5
RUN_NAME_MAX = 200

_SCHEMA = """
CREATE TABLE IF NOT EXISTS flexflip_runs (
    run TEXT PRIMARY KEY, manifest JSONB NOT NULL, created_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    status TEXT NOT NULL DEFAULT 'created', design_open BOOLEAN NOT NULL DEFAULT false);
CREATE TABLE IF NOT EXISTS flexflip_plan (
    run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE, trial_index INTEGER NOT NULL,
    config_index INTEGER NOT NULL, repeat INTEGER NOT NULL,
    x_mm DOUBLE PRECISION NOT NULL, z_mm DOUBLE PRECISION NOT NULL, theta_deg DOUBLE PRECISION NOT NULL,
    batch INTEGER DEFAULT 0, sentinel INTEGER NOT NULL DEFAULT 0 CHECK (sentinel IN (0, 1)),
    state TEXT NOT NULL DEFAULT 'queued' CHECK (state IN ('queued', 'claimed', 'done')),
    owner TEXT, claimed_at TIMESTAMPTZ, lease_expires_at TIMESTAMPTZ,
    PRIMARY KEY (run, trial_index));
CREATE INDEX IF NOT EXISTS flexflip_plan_queue ON flexflip_plan (run, batch NULLS FIRST, trial_index) WHERE state = 'queued';
CREATE INDEX IF NOT EXISTS flexflip_plan_claimed ON flexflip_plan (run, lease_expires_at) WHERE state = 'claimed';
CREATE TABLE IF NOT EXISTS flexflip_trials (
    run TEXT NOT NULL, trial_index INTEGER NOT NULL,
    config_index INTEGER NOT NULL, repeat INTEGER NOT NULL,
    x_mm DOUBLE PRECISION NOT NULL, z_mm DOUBLE PRECISION NOT NULL, theta_deg DOUBLE PRECISION NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN ('success', 'failure', 'fault', 'excluded')),
    failure_mode TEXT, success INTEGER CHECK (success IN (0, 1)), reason TEXT,
    started_at TEXT NOT NULL, duration_s DOUBLE PRECISION, wall_s DOUBLE PRECISION, attempt INTEGER NOT NULL,
    tcp_x_mm DOUBLE PRECISION, tcp_y_mm DOUBLE PRECISION, tcp_z_mm DOUBLE PRECISION,
    p1_readback_mpa DOUBLE PRECISION, p2_readback_mpa DOUBLE PRECISION, phase_s TEXT, evidence TEXT,
    rig_profile TEXT, rig_profile_hash TEXT, rig_host TEXT, worker TEXT, batch INTEGER,
    sentinel INTEGER DEFAULT 0 CHECK (sentinel IN (0, 1)),
    committed_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    PRIMARY KEY (run, trial_index),
    FOREIGN KEY (run, trial_index) REFERENCES flexflip_plan(run, trial_index) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS flexflip_attempts (
    id BIGSERIAL PRIMARY KEY, run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE,
    trial_index INTEGER NOT NULL, attempt INTEGER NOT NULL, outcome TEXT NOT NULL, reason TEXT,
    started_at TEXT NOT NULL, duration_s DOUBLE PRECISION,
    rig_profile TEXT, rig_profile_hash TEXT, rig_host TEXT, worker TEXT);
CREATE INDEX IF NOT EXISTS flexflip_attempts_trial ON flexflip_attempts (run, trial_index);
CREATE TABLE IF NOT EXISTS flexflip_batches (
    run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE, batch INTEGER NOT NULL,
    n_trials_before INTEGER NOT NULL, created_at TEXT NOT NULL, decision JSONB NOT NULL, decision_text TEXT,
    PRIMARY KEY (run, batch));
CREATE TABLE IF NOT EXISTS flexflip_exclusions (
    id BIGSERIAL PRIMARY KEY, run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE,
    trial_index INTEGER NOT NULL, action TEXT NOT NULL CHECK (action IN ('exclude', 'include')),
    reason TEXT NOT NULL, who TEXT NOT NULL, at TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS flexflip_events (
    id BIGSERIAL PRIMARY KEY, run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE,
    line TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS flexflip_workers (
    run TEXT NOT NULL REFERENCES flexflip_runs(run) ON DELETE CASCADE, worker TEXT NOT NULL,
    rig_profile TEXT, rig_profile_hash TEXT, rig_host TEXT, pid INTEGER,
    status TEXT NOT NULL, current_trial INTEGER, rig_time_s DOUBLE PRECISION NOT NULL DEFAULT 0,
    lease_s DOUBLE PRECISION, started_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    last_seen TIMESTAMPTZ NOT NULL DEFAULT now(), PRIMARY KEY (run, worker));
"""
_SCHEMA_LOCK = 0x666C6578  # advisory lock id: two first workers never race on CREATE TABLE

# A store made by an older flexflip gets what it lacks when a run is next created, pushed or
# worked in it (each step only if missing: an ALTER takes a lock that would stall the workers).
# Its runs read as before: no sentinel trial, no exclusion, no event, a decision's text as JSONB
# gives it back.
_MIGRATIONS = (
    ("flexflip_plan", "sentinel", "ALTER TABLE flexflip_plan ADD COLUMN sentinel INTEGER NOT NULL DEFAULT 0"),
    ("flexflip_trials", "sentinel", "ALTER TABLE flexflip_trials ADD COLUMN sentinel INTEGER DEFAULT 0"),
    ("flexflip_batches", "decision_text", "ALTER TABLE flexflip_batches ADD COLUMN decision_text TEXT"),
)
# A grid run's plan keeps its batch NULL, as the SQLite journal's does (so push + pull is exact);
# the queue hands out the plan made at creation (NULL) first, then the batches in order.
_BATCH_NULLABLE = "ALTER TABLE flexflip_plan ALTER COLUMN batch DROP NOT NULL"

_PLAN_COLUMNS = ("trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "batch", "sentinel")

# A worker asked to stop (shared_stop.request_stop): it finishes its trial, then stops. The state
# stays until the worker writes a final one (stopped, finished, ...); 'running' or 'paused' from
# the worker itself do not overwrite it, so a request is never lost between two heartbeats.
STOPPING = "stopping"
_KEEP_STOPPING = (f"CASE WHEN status = '{STOPPING}' AND %s IN ('running', 'paused') THEN status ELSE %s END")


def _planned(row) -> PlannedTrial:
    """A plan row (`_PLAN_COLUMNS`) as a PlannedTrial."""
    batch = row[6]
    return PlannedTrial(int(row[0]), int(row[1]), int(row[2]), row[3], row[4], row[5],
                        None if batch is None else int(batch), sentinel=bool(row[7]))


def _batch_of(t: PlannedTrial, default: int | None) -> int | None:
    return default if t.batch is None else int(t.batch)

_ISO = "YYYY-MM-DD\"T\"HH24:MI:SS.MS\"+00:00\""  # the SQLite journal's started_at format, in UTC


# --- where the store is ------------------------------------------------------------------


@dataclass(frozen=True)
class SharedRun:
    """A run in a shared store: the database URL and the run's name."""

    url: str
    name: str

    def __str__(self) -> str:
        return f"{redact(self.url)} run {self.name}"

    def read_trials(self):
        """The final trial rows, in run order, as the SQLite journal's DataFrame (plus worker), as
        `flexflip exclude` left them."""
        return read_shared_trials(self)

    def read_manifest(self) -> dict[str, Any]:
        """The run's manifest, as `manifest.json` holds a local run's."""
        return read_shared_manifest(self)

    def read_batches(self) -> list[dict[str, Any]]:
        """An adaptive design's decisions in batch order (empty for a grid sweep)."""
        return list(read_table(self, "batches")["decision"])


def redact(url: str) -> str:
    """The URL without its password, for messages."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


def check_url(url: str) -> str:
    """A `postgresql://USER@HOST:PORT/DB` URL, checked; InputError naming what is wrong."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise InputError(f"--store: malformed URL {redact(url)!r}: {exc}") from None
    if parts.scheme not in ("postgresql", "postgres"):
        raise InputError(f"--store: expected postgresql://USER@HOST:PORT/DB, got {redact(url)!r}")
    if not parts.hostname:
        raise InputError(f"--store: no host in {redact(url)!r} (expected postgresql://USER@HOST:PORT/DB)")
    if port == 0:
        raise InputError(f"--store: port 0 in {redact(url)!r}")
    db = parts.path.lstrip("/")
    if not db or "/" in db:
        raise InputError(f"--store: no database name in {redact(url)!r} (expected postgresql://USER@HOST:PORT/DB)")
    return url


def check_run_name(name: str) -> str:
    if not name or len(name) > RUN_NAME_MAX or not name.isprintable() or name != name.strip():
        raise InputError(f"--run: a run name is 1–{RUN_NAME_MAX} printable characters, got {name!r}")
    return name


def _psycopg():
    try:
        import psycopg
    except ImportError:
        raise InputError("a shared store needs psycopg: pip install 'flexflip[postgres]'") from None
    return psycopg


def connect(url: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """An autocommit connection, or StoreUnavailable (exit 3) within the connect timeout."""
    psycopg = _psycopg()
    check_url(url)
    try:
        # Keepalives and a TCP user timeout: a server that vanishes mid-query is noticed in
        # seconds, not after the kernel's default of many minutes.
        return psycopg.connect(
            url, autocommit=True, connect_timeout=max(2, math.ceil(timeout_s)), application_name="flexflip",
            keepalives=1, keepalives_idle=5, keepalives_interval=2, keepalives_count=3, tcp_user_timeout=15000,
        )
    except psycopg.OperationalError as exc:
        raise StoreUnavailable(f"cannot reach the run store {redact(url)}: {_first_line(exc)}") from None
    except psycopg.ProgrammingError as exc:
        raise InputError(f"--store: {redact(url)}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _lost(exc: BaseException, url: str) -> StoreUnavailable:
    return StoreUnavailable(f"lost the run store {redact(url)}: {_first_line(exc)}")


def _db_errors():
    psycopg = _psycopg()
    return (psycopg.OperationalError, psycopg.InterfaceError)


def ensure_schema(conn) -> None:
    """The store's tables, made on first use, and what an older flexflip's store lacks added."""
    if _schema_current(conn):
        return
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
        conn.execute(_SCHEMA)
        for table, column, alter in _MIGRATIONS:
            if not _has_column(conn, table, column):
                conn.execute(alter)
        nullable = conn.execute(
            "SELECT NOT attnotnull FROM pg_attribute WHERE attrelid = to_regclass('flexflip_plan') AND attname = 'batch'"
        ).fetchone()[0]
        if not nullable:
            conn.execute(_BATCH_NULLABLE)
        conn.execute("DROP INDEX IF EXISTS flexflip_plan_queued")  # the queue's index before NULLS FIRST


def _has_column(conn, table: str, column: str) -> bool:
    return conn.execute(
        "SELECT 1 FROM pg_attribute WHERE attrelid = to_regclass(%s) AND attname = %s AND NOT attisdropped",
        (table, column)).fetchone() is not None


def _schema_current(conn) -> bool:
    """Whether every table and column of this flexflip's schema is there (one cheap query)."""
    return conn.execute(
        "SELECT to_regclass('flexflip_events') IS NOT NULL AND to_regclass('flexflip_exclusions') IS NOT NULL"
        " AND to_regclass('flexflip_plan_queue') IS NOT NULL"
        " AND (SELECT COUNT(*) FROM pg_attribute WHERE NOT attisdropped AND ("
        "  (attrelid = to_regclass('flexflip_plan') AND attname = 'sentinel')"
        "  OR (attrelid = to_regclass('flexflip_trials') AND attname = 'sentinel')"
        "  OR (attrelid = to_regclass('flexflip_batches') AND attname = 'decision_text')"
        "  OR (attrelid = to_regclass('flexflip_plan') AND attname = 'batch' AND NOT attnotnull))) = 4"
    ).fetchone()[0]


def _run_row(conn, run: str) -> dict[str, Any]:
    row = conn.execute("SELECT manifest FROM flexflip_runs WHERE run = %s", (run,)).fetchone()
    if row is None:
        raise StoreError(f"no run named {run!r} in the store (create it with `flexflip sweep --store URL --run {run}`)")
    return row[0]


def _has_schema(conn) -> bool:
    return conn.execute("SELECT to_regclass('flexflip_runs') IS NOT NULL").fetchone()[0]


# --- creating a run ----------------------------------------------------------------------


def _refuse_taken(conn, name: str, advice: str) -> None:
    """Inside the creating transaction: lock the runs table against a concurrent creator, and
    refuse a name the store already holds."""
    conn.execute("LOCK TABLE flexflip_runs IN SHARE ROW EXCLUSIVE MODE")
    if conn.execute("SELECT 1 FROM flexflip_runs WHERE run = %s", (name,)).fetchone():
        raise StoreError(f"the store already holds a run named {name!r}; {advice}")


def create_shared_run(
    ref: SharedRun, manifest: dict[str, Any], plan: list[PlannedTrial], *, batch: int | None = None,
    design_open: bool = False
) -> None:
    """Write the run (manifest + plan) in one transaction; refused if the name is taken."""
    from flexflip_cli.stores.sqlite import full_manifest

    check_run_name(ref.name)
    conn = connect(ref.url)
    try:
        ensure_schema(conn)
        with conn.transaction():
            _refuse_taken(conn, ref.name, f"join it with `flexflip worker --store URL --run {ref.name} --profile P`")
            full = {**full_manifest(manifest, len(plan)), "store": "postgresql", "run": ref.name}
            conn.execute(
                "INSERT INTO flexflip_runs (run, manifest, design_open) VALUES (%s, %s, %s)",
                (ref.name, json.dumps(full, default=str), design_open),
            )
            _insert_plan(conn, ref.name, plan, batch)
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()


def _insert_plan(conn, run: str, plan: list[PlannedTrial], batch: int | None, done: set[int] = frozenset()) -> None:
    """COPY planned trials into the queue; a trial without a batch number gets `batch` (None:
    kept without one, as a pushed grid run's plan)."""
    with conn.cursor().copy(
        "COPY flexflip_plan (run, trial_index, config_index, repeat, x_mm, z_mm, theta_deg, batch, sentinel, state)"
        " FROM STDIN"
    ) as copy:
        for t in plan:
            state = "done" if t.trial_index in done else "queued"
            copy.write_row((run, t.trial_index, t.config_index, t.repeat, t.x_mm, t.z_mm, t.theta_deg,
                            _batch_of(t, batch), int(t.sentinel), state))


def append_plan(ref: SharedRun, trials: list[PlannedTrial], batch: int, *, design_open: bool | None = None) -> None:
    """Add planned trials (one batch of an adaptive design) to a shared run; workers pick them up.

    `trial_index` values must be new. `design_open` True tells idle workers to wait for more
    batches instead of finishing when the queue is empty; set it False with the last batch.
    """
    conn = connect(ref.url)
    try:
        with conn.transaction():
            manifest = _run_row(conn, ref.name)
            _insert_plan(conn, ref.name, trials, batch)
            n = conn.execute("SELECT COUNT(*) FROM flexflip_plan WHERE run = %s", (ref.name,)).fetchone()[0]
            manifest["n_trials"] = int(n)
            conn.execute("UPDATE flexflip_runs SET manifest = %s WHERE run = %s", (json.dumps(manifest, default=str), ref.name))
            if design_open is not None:
                set_design_open(ref, design_open, conn=conn)
    except _psycopg().errors.UniqueViolation:
        raise StoreError(f"run {ref.name!r}: a trial_index of the new batch is already planned") from None
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()


def set_design_open(ref: SharedRun, is_open: bool, *, conn=None) -> None:
    """Whether more batches may come (workers with an empty queue wait while it is True)."""
    own = conn is None
    conn = conn or connect(ref.url)
    try:
        conn.execute("UPDATE flexflip_runs SET design_open = %s WHERE run = %s", (is_open, ref.name))
    finally:
        if own:
            conn.close()


def list_shared_runs(url: str) -> list[str]:
    """The names of the runs a store holds, in order (none for a store flexflip never wrote)."""
    conn = connect(url)
    try:
        if not _has_schema(conn):
            return []
        return [r[0] for r in conn.execute("SELECT run FROM flexflip_runs ORDER BY run").fetchall()]
    except _db_errors() as exc:
        raise _lost(exc, url) from None
    finally:
        conn.close()


def read_shared_manifest(ref: SharedRun) -> dict[str, Any]:
    conn = connect(ref.url)
    try:
        if not _has_schema(conn):
            raise StoreError(f"no run named {ref.name!r} in the store (it holds no flexflip runs)")
        return _run_row(conn, ref.name)
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()


def lease_seconds(profile_runner: dict[str, Any], est_trial_s: float) -> float:
    """The profile's `lease_s`, or three times the estimated trial time (at least 30 s)."""
    given = float(profile_runner.get("lease_s") or 0.0)
    return given if given > 0 else max(30.0, 3.0 * est_trial_s)


# --- a worker's store --------------------------------------------------------------------


class SharedRunStore:
    """One worker's view of a shared run: the RunStore interface over PostgreSQL, with leases."""

    def __init__(self, ref: SharedRun, rig: RigIdentity, lease_s: float, *, notify: Callable[[str], None] | None = None):
        self.ref = ref
        self.path = ref  # what the CLI prints as "run"
        self.rig = rig
        self.lease_s = float(lease_s)
        self.worker = f"{rig.host}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.notify = notify or (lambda msg: None)
        self.should_stop: Callable[[], bool] = lambda: False
        # `flexflip stop --store URL --run R` (request_stop): what the heartbeat calls when it reads it.
        self.on_stop_request: Callable[[], None] = lambda: None
        # Whether this rig may run a trial (its profile's limits); trials appended after the worker
        # joined (an adaptive batch) are checked as they are claimed, and a refused one is left
        # in the queue for a rig that can run it.
        self.accepts: Callable[[PlannedTrial], str | None] = lambda t: None
        self._refused: set[int] = set()
        self.conn = connect(ref.url)
        self._faults: dict[int, int] = {}
        self._claimed: int | None = None  # the trial this worker holds a lease on
        self._in_flight: int | None = None  # begun and not yet recorded
        self._rig_time_s = 0.0
        self._status = "created"
        self._last_reap = 0.0
        self._lost = threading.Event()  # the heartbeat cannot reach the store
        self._claim_lost = threading.Event()  # the heartbeat found our lease taken over
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None
        try:
            if not _has_schema(self.conn):
                raise StoreError(f"no run named {ref.name!r} in the store (it holds no flexflip runs)")
            self.manifest = _run_row(self.conn, ref.name)
            ensure_schema(self.conn)  # a run made by an older flexflip: its store gets the sentinel columns
        except BaseException:
            self.conn.close()
            raise

    # --- joining and leaving ------------------------------------------------------------

    def register(self) -> None:
        """Add this worker to the run and start its heartbeat (after the plan was checked)."""
        with self._db():
            self.conn.execute(
                "INSERT INTO flexflip_workers (run, worker, rig_profile, rig_profile_hash, rig_host, pid, status, lease_s)"
                " VALUES (%s, %s, %s, %s, %s, %s, 'running', %s)",
                (self.ref.name, self.worker, *self.rig.values(), os.getpid(), self.lease_s),
            )
        self._heartbeat = threading.Thread(target=self._beat, name="flexflip-heartbeat", daemon=True)
        self._heartbeat.start()

    def close(self) -> None:
        """Give back a claim not committed (the trial goes back to the queue), stop the heartbeat."""
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=5)
        try:
            self._release(f"worker {self.worker} stopped during this trial")
            status = "finished" if self._nothing_left() else self._status
            if status == "finished" and self.should_stop():  # asked to stop (Ctrl-C, `flexflip stop`) with trials left
                status = "stopped"
            self.conn.execute(
                "UPDATE flexflip_workers SET status = %s, current_trial = NULL, last_seen = now(), rig_time_s = %s"
                " WHERE run = %s AND worker = %s",
                (status, self._rig_time_s, self.ref.name, self.worker),
            )
        except Exception:  # noqa: BLE001 - best effort: if the store is gone, the lease expires and
            pass  # another worker records the attempt
        finally:
            self.conn.close()

    def _release(self, reason: str) -> None:
        if self._claimed is None:
            return
        with self.conn.transaction():
            if self._in_flight is not None:
                self._insert_attempt(self._in_flight, 0, "aborted", reason, _utc_now(), 0.0)
            self.conn.execute(
                "UPDATE flexflip_plan SET state = 'queued', owner = NULL, claimed_at = NULL, lease_expires_at = NULL"
                " WHERE run = %s AND trial_index = %s AND owner = %s AND state = 'claimed'",
                (self.ref.name, self._claimed, self.worker),
            )
        self._claimed = self._in_flight = None

    # --- the connection -----------------------------------------------------------------

    def _db(self):
        return _DbGuard(self)

    def check_link(self) -> None:
        """Raise if the heartbeat lost the store or our lease: the rig must not go on with this trial."""
        if self._claim_lost.is_set():
            self._claim_lost.clear()
            raise ClaimLost(f"the lease on trial {self._claimed} was taken over; leaving it to its new owner")
        if self._lost.is_set():
            raise StoreUnavailable(f"lost the run store {redact(self.ref.url)} (no heartbeat)")

    def reconnect(self, *, backoff_s: tuple[float, ...] = (0.5, 1, 2, 4, 8), max_wait_s: float = 15.0,
                  should_give_up: Callable[[], bool] = lambda: False) -> None:
        """Reconnect, retrying with growing waits, until the store answers (or we give up)."""
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - the old connection is gone either way
            pass
        attempt = 0
        while True:
            try:
                self.conn = connect(self.ref.url)
                break
            except StoreUnavailable as exc:
                wait = backoff_s[attempt] if attempt < len(backoff_s) else max_wait_s
                attempt += 1
                self.notify(f"flexflip: {exc}; retrying in {wait:g} s (rig is safe)")
                deadline = time.monotonic() + wait
                while time.monotonic() < deadline:
                    if should_give_up():
                        raise
                    time.sleep(0.05)
        self._lost.clear()
        with self._db():
            if self._claimed is not None:
                owner = self.conn.execute(
                    "SELECT owner, state FROM flexflip_plan WHERE run = %s AND trial_index = %s",
                    (self.ref.name, self._claimed),
                ).fetchone()
                if owner is None or owner[0] != self.worker or owner[1] != "claimed":
                    self._claimed = self._in_flight = None  # committed before the loss, or taken over
                elif self._in_flight is not None:
                    self.record_attempt(self._in_flight, 0, "aborted", "the run store was unreachable during this trial",
                                        _utc_now(), 0.0)
            self.conn.execute(
                f"UPDATE flexflip_workers SET status = {_KEEP_STOPPING}, last_seen = now() WHERE run = %s AND worker = %s",
                ("running", "running", self.ref.name, self.worker),
            )
        self.notify("flexflip: the run store is back; going on")

    def _beat(self) -> None:
        """Renew our lease and say we are alive every quarter lease; note when the store is gone."""
        interval = max(0.2, self.lease_s / 4)
        conn = None
        while not self._stop.wait(interval):
            try:
                if conn is None:
                    conn = connect(self.ref.url, timeout_s=max(2.0, interval))
                claimed = self._claimed
                if claimed is not None:
                    cur = conn.execute(
                        "UPDATE flexflip_plan SET lease_expires_at = now() + make_interval(secs => %s)"
                        " WHERE run = %s AND trial_index = %s AND owner = %s AND state = 'claimed'",
                        (self.lease_s, self.ref.name, claimed, self.worker),
                    )
                    if cur.rowcount == 0:
                        row = conn.execute("SELECT state FROM flexflip_plan WHERE run = %s AND trial_index = %s",
                                           (self.ref.name, claimed)).fetchone()
                        # 'done': our own commit raced this beat; anything else: taken over.
                        if (row is None or row[0] != "done") and self._claimed == claimed:
                            self._claim_lost.set()
                row = conn.execute(
                    "UPDATE flexflip_workers SET last_seen = now(), current_trial = %s, rig_time_s = %s,"
                    f" status = {_KEEP_STOPPING} WHERE run = %s AND worker = %s RETURNING status",
                    (self._in_flight, self._rig_time_s, self._status, self._status, self.ref.name, self.worker),
                ).fetchone()
                self._lost.clear()
                if row is not None and row[0] == STOPPING:
                    self.on_stop_request()
            except Exception:  # noqa: BLE001 - any failure here means: the store is not reachable now
                self._lost.set()
                if conn is not None:
                    try:
                        conn.close()
                    except Exception:  # noqa: BLE001
                        pass
                conn = None
        if conn is not None:
            conn.close()

    # --- reading (the RunStore interface) -----------------------------------------------

    def plan(self) -> list[PlannedTrial]:
        with self._db():
            rows = self.conn.execute(
                f"SELECT {', '.join(_PLAN_COLUMNS)} FROM flexflip_plan WHERE run = %s ORDER BY trial_index",
                (self.ref.name,),
            ).fetchall()
        return [_planned(r) for r in rows]

    def done_indices(self) -> set[int]:
        with self._db():
            rows = self.conn.execute("SELECT trial_index FROM flexflip_trials WHERE run = %s", (self.ref.name,))
            return {r[0] for r in rows}

    def counts(self) -> dict[str, int]:
        with self._db():
            rows = self.conn.execute(
                "SELECT outcome, COUNT(*) FROM flexflip_trials WHERE run = %s GROUP BY outcome", (self.ref.name,)
            ).fetchall()
        return {k: int(v) for k, v in rows}

    def state(self) -> dict[str, str]:
        """This worker's state: a new worker starts with no trial in flight (leases handle crashes);
        `updated_at` is its last heartbeat in the store (empty before it registered)."""
        with self._db():
            row = self.conn.execute(
                f"SELECT to_char(last_seen AT TIME ZONE 'UTC', '{_ISO}') FROM flexflip_workers WHERE run = %s AND worker = %s",
                (self.ref.name, self.worker)).fetchone()
        return {"status": self._status, "current_trial": "", "rig_time_s": f"{self._rig_time_s:.3f}",
                "updated_at": row[0] if row else ""}

    def heartbeat(self, rig_time_s: float) -> None:
        """Say this worker is alive (its `last_seen`), with its rig time; the lease's own heartbeat
        thread does this every quarter lease while the worker runs."""
        self._rig_time_s = rig_time_s
        with self._db():
            self.conn.execute("UPDATE flexflip_workers SET last_seen = now(), rig_time_s = %s WHERE run = %s AND worker = %s",
                              (rig_time_s, self.ref.name, self.worker))

    def read_trials(self):
        """The trial rows as the analyses read them (`read_shared_trials`)."""
        return read_shared_trials(self.ref)

    def fault_attempts(self) -> dict[int, int]:
        """Faulted attempts per trial, filled in as trials are claimed (faults on other rigs count)."""
        return self._faults

    def remaining_trials(self, plan: list[PlannedTrial], done: set[int]) -> Iterator[PlannedTrial]:
        """Claim trials one at a time until none is left (waiting for claims other workers hold)."""
        while True:
            t = self._claim_next()
            if t is not None:
                yield t
                continue
            if self._nothing_left():
                return
            # Others hold the last claims: wait, so a trial whose worker dies is still run.
            deadline = time.monotonic() + max(0.2, min(2.0, self.lease_s / 4))
            while time.monotonic() < deadline:
                if self.should_stop():
                    return
                time.sleep(0.05)
            self._last_reap = 0.0

    def _claim_next(self) -> PlannedTrial | None:
        while True:
            refusal: list = []
            t = self._claim_one(refusal)
            if not refusal:
                return t
            trial, why = refusal
            self._refused.add(trial.trial_index)
            self.notify(f"flexflip: trial {trial.trial_index} is outside this rig's limits ({why}); left to another rig")

    def _claim_one(self, refusal: list) -> PlannedTrial | None:
        name, me = self.ref.name, self.worker
        if self.should_stop():
            return None
        with self._db(), self.conn.transaction():
            if self._claimed is not None:
                # Still ours (after a reconnect, or a trial whose lease we kept): go on with it.
                row = self.conn.execute(
                    f"UPDATE flexflip_plan SET lease_expires_at = now() + make_interval(secs => %s)"
                    f" WHERE run = %s AND trial_index = %s AND owner = %s AND state = 'claimed'"
                    f" RETURNING {', '.join(_PLAN_COLUMNS)}",
                    (self.lease_s, name, self._claimed, me),
                ).fetchone()
                if row is None:
                    self._claimed = self._in_flight = None
            else:
                row = None
            if row is None:
                if time.monotonic() - self._last_reap > self.lease_s / 4:
                    self._reap_expired()
                    self._last_reap = time.monotonic()
                row = self.conn.execute(
                    f"UPDATE flexflip_plan SET state = 'claimed', owner = %s, claimed_at = now(),"
                    f" lease_expires_at = now() + make_interval(secs => %s)"
                    f" WHERE run = %s AND trial_index = ("
                    f"  SELECT trial_index FROM flexflip_plan WHERE run = %s AND state = 'queued'"
                    f"  AND NOT (trial_index = ANY(%s))"
                    f"  ORDER BY batch NULLS FIRST, trial_index FOR UPDATE SKIP LOCKED LIMIT 1)"
                    f" RETURNING {', '.join(_PLAN_COLUMNS)}",
                    (me, self.lease_s, name, name, sorted(self._refused)),
                ).fetchone()
                if row is None:
                    return None
                why = self.accepts(_planned(row))
                if why:
                    refusal.extend([_planned(row), why])
                    raise _psycopg().Rollback()  # the claim is undone: the trial stays queued
            t = _planned(row)
            n = self.conn.execute(
                "SELECT COUNT(*) FROM flexflip_attempts WHERE run = %s AND trial_index = %s AND outcome = 'fault'",
                (name, t.trial_index),
            ).fetchone()[0]
        if refusal:  # rolled back above
            return None
        self._faults[t.trial_index] = int(n)
        self._claimed = t.trial_index
        self._claim_lost.clear()
        return t

    # --- batches of an adaptive design (the same calls as the SQLite store's) --------------

    def append_batch(self, number: int, trials: list[PlannedTrial], decision: dict[str, Any]) -> bool:
        """Append one batch's trials to the plan with its design decision, in one transaction.

        Every worker of an adaptive run whose queue runs dry plans the next batch (from the same
        journal and seed, so the same batch). (run, batch) is a primary key: one append wins, the
        others return False and go on claiming what the winner planned. A batch whose number is
        new but whose trial indices are taken is refused (StoreError)."""
        psycopg = _psycopg()
        try:
            with self._db(), self.conn.transaction():
                # Serialises the planners of one run: the loser waits here, then finds the batch.
                self.conn.execute("SELECT 1 FROM flexflip_runs WHERE run = %s FOR UPDATE", (self.ref.name,))
                taken = self.conn.execute("SELECT 1 FROM flexflip_batches WHERE run = %s AND batch = %s",
                                          (self.ref.name, number)).fetchone()
                if taken:
                    return False
                n_before = self.conn.execute("SELECT COUNT(*) FROM flexflip_plan WHERE run = %s", (self.ref.name,)).fetchone()[0]
                text = json.dumps({**decision, "planned_by": self.worker}, default=float)
                self.conn.execute(
                    "INSERT INTO flexflip_batches (run, batch, n_trials_before, created_at, decision, decision_text)"
                    " VALUES (%s, %s, %s, %s, %s, %s)", (self.ref.name, number, n_before, _utc_now(), text, text),
                )
                _insert_plan(self.conn, self.ref.name, trials, number)
        except psycopg.errors.UniqueViolation:
            raise StoreError(f"run {self.ref.name!r}: a trial index of batch {number} is already planned") from None
        return True

    def batches(self) -> list[dict[str, Any]]:
        """The adaptive design's decisions, in batch order (empty for a grid sweep)."""
        with self._db():
            rows = self.conn.execute("SELECT decision FROM flexflip_batches WHERE run = %s ORDER BY batch",
                                     (self.ref.name,)).fetchall()
        return [r[0] for r in rows]

    def judged_trials(self) -> list[tuple[float, float, float, int]]:
        """(x_mm, z_mm, theta_deg, success) of every success/failure trial but the sentinel's, in run order."""
        with self._db():
            return [tuple(r) for r in self.conn.execute(
                "SELECT x_mm, z_mm, theta_deg, success FROM flexflip_trials WHERE run = %s AND success IS NOT NULL"
                " AND COALESCE(sentinel, 0) = 0 ORDER BY trial_index", (self.ref.name,))]

    def sentinel_history(self) -> list[tuple[int, bool]]:
        """(trial_index, success) of every judged sentinel trial, in run order (every rig's)."""
        with self._db():
            rows = self.conn.execute(
                "SELECT trial_index, success FROM flexflip_trials WHERE run = %s AND sentinel = 1"
                " AND outcome IN ('success', 'failure') ORDER BY trial_index", (self.ref.name,)).fetchall()
        return [(int(i), bool(s)) for i, s in rows]

    def _reap_expired(self) -> int:
        """Return expired leases to the queue, recording each abandoned attempt as aborted."""
        cur = self.conn.execute(
            f"""
            WITH expired AS (
                SELECT trial_index, owner, claimed_at FROM flexflip_plan
                WHERE run = %(run)s AND state = 'claimed' AND lease_expires_at < now() AND owner <> %(me)s
                FOR UPDATE SKIP LOCKED),
            returned AS (
                UPDATE flexflip_plan p SET state = 'queued', owner = NULL, claimed_at = NULL, lease_expires_at = NULL
                FROM expired e WHERE p.run = %(run)s AND p.trial_index = e.trial_index
                RETURNING e.trial_index, e.owner, e.claimed_at)
            INSERT INTO flexflip_attempts (run, trial_index, attempt, outcome, reason, started_at, duration_s,
                                           rig_profile, rig_profile_hash, rig_host, worker)
            SELECT %(run)s, r.trial_index, 0, 'aborted',
                   'lease of worker ' || r.owner || ' expired (no heartbeat for '
                       || COALESCE(w.lease_s, %(lease)s) || ' s); trial returned to the queue',
                   to_char(r.claimed_at AT TIME ZONE 'UTC', '{_ISO}'),
                   EXTRACT(EPOCH FROM now() - r.claimed_at), w.rig_profile, w.rig_profile_hash, w.rig_host, r.owner
            FROM returned r LEFT JOIN flexflip_workers w ON w.run = %(run)s AND w.worker = r.owner
            """,
            {"run": self.ref.name, "me": self.worker, "lease": self.lease_s},
        )
        if cur.rowcount:
            self.conn.execute(
                "UPDATE flexflip_workers w SET status = 'lost' WHERE run = %s AND status = 'running'"
                " AND last_seen < now() - make_interval(secs => COALESCE(w.lease_s, %s))",
                (self.ref.name, self.lease_s),
            )
        return cur.rowcount

    def own_count(self) -> int:
        """Trials this worker committed."""
        with self._db():
            return int(self.conn.execute("SELECT COUNT(*) FROM flexflip_trials WHERE run = %s AND worker = %s",
                                         (self.ref.name, self.worker)).fetchone()[0])

    def _nothing_left(self) -> bool:
        with self._db():
            row = self.conn.execute(
                "SELECT (SELECT COUNT(*) FROM flexflip_plan WHERE run = %s AND state <> 'done'"
                "        AND NOT (trial_index = ANY(%s))),"
                " (SELECT design_open FROM flexflip_runs WHERE run = %s)",
                (self.ref.name, sorted(self._refused), self.ref.name),
            ).fetchone()
        return row[0] == 0 and not row[1]

    # --- writing (each call one transaction) --------------------------------------------

    def begin_trial(self, trial_index: int, rig_time_s: float) -> None:
        """Renew the lease as the attempt starts; ClaimLost if it is no longer ours."""
        self._rig_time_s = rig_time_s
        self._status = "running"
        with self._db():
            cur = self.conn.execute(
                "UPDATE flexflip_plan SET lease_expires_at = now() + make_interval(secs => %s)"
                " WHERE run = %s AND trial_index = %s AND owner = %s AND state = 'claimed'",
                (self.lease_s, self.ref.name, trial_index, self.worker),
            )
        if cur.rowcount == 0:
            self._claimed = self._in_flight = None
            raise ClaimLost(f"trial {trial_index} is no longer claimed by this worker; leaving it")
        self._in_flight = trial_index

    def record_trial(self, row: TrialRow, rig_time_s: float) -> None:
        """Commit the row and release the claim in one transaction, only if the lease is still ours."""
        i = row.trial.trial_index
        lost = False
        with self._db():
            with self.conn.transaction():
                done = self.conn.execute(
                    "UPDATE flexflip_plan SET state = 'done', owner = NULL, lease_expires_at = NULL"
                    " WHERE run = %s AND trial_index = %s AND owner = %s AND state = 'claimed' RETURNING trial_index",
                    (self.ref.name, i, self.worker),
                ).fetchone()
                if done is None:
                    lost = True
                    raise _psycopg().Rollback()
                self.conn.execute(_INSERT_TRIAL, (self.ref.name, *row.values(), *self.rig.values(), self.worker,
                                                  int(row.trial.sentinel)))
                self.conn.execute(
                    "UPDATE flexflip_workers SET rig_time_s = %s, current_trial = NULL, last_seen = now()"
                    " WHERE run = %s AND worker = %s",
                    (rig_time_s, self.ref.name, self.worker),
                )
        self._rig_time_s = rig_time_s
        self._claimed = self._in_flight = None
        if lost:
            raise ClaimLost(f"trial {i}: the lease was taken over while it ran; its row is the new owner's")

    def record_attempt(
        self, trial_index: int, attempt: int, outcome: str, reason: str, started_at: str, duration_s: float
    ) -> None:
        with self._db():
            self._insert_attempt(trial_index, attempt, outcome, reason, started_at, duration_s)
        if trial_index == self._in_flight:
            self._in_flight = None

    def _insert_attempt(self, trial_index, attempt, outcome, reason, started_at, duration_s) -> None:
        self.conn.execute(
            "INSERT INTO flexflip_attempts (run, trial_index, attempt, outcome, reason, started_at, duration_s,"
            " rig_profile, rig_profile_hash, rig_host, worker) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
            (self.ref.name, trial_index, attempt, outcome, reason, started_at, duration_s, *self.rig.values(), self.worker),
        )

    def set_status(self, status: str, **extra: Any) -> None:
        self._status = status
        if "rig_time_s" in extra:
            self._rig_time_s = float(extra["rig_time_s"])
        with self._db():
            self.conn.execute(
                f"UPDATE flexflip_workers SET status = {_KEEP_STOPPING}, rig_time_s = %s, last_seen = now()"
                " WHERE run = %s AND worker = %s",
                (status, status, self._rig_time_s, self.ref.name, self.worker),
            )


# The journal's columns, then the rig's, the worker and the sentinel flag.
_TRIAL_INSERT_COLUMNS = TRIAL_COLUMNS + RIG_COLUMNS + ("worker", "sentinel")
_INSERT_TRIAL = (
    f"INSERT INTO flexflip_trials (run, {', '.join(_TRIAL_INSERT_COLUMNS)})"
    f" VALUES ({', '.join(['%s'] * (len(_TRIAL_INSERT_COLUMNS) + 1))})"
)


class _DbGuard:
    """Turns a lost connection into StoreUnavailable (the worker makes its rig safe and retries)."""

    def __init__(self, store: SharedRunStore) -> None:
        self.store = store

    def __enter__(self) -> None:
        if self.store.conn.closed:
            raise StoreUnavailable(f"lost the run store {redact(self.store.ref.url)} (connection closed)")

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            return False
        if issubclass(exc_type, _db_errors()):
            raise _lost(exc, self.store.ref.url) from None
        return False


def _utc_now() -> str:
    from flexflip_cli.stores.sqlite import utc_now

    return utc_now()


# --- reading a shared run whole (analysis, status, pull) ---------------------------------


_ORDER = {"trials": "trial_index", "attempts": "id", "plan": "trial_index", "workers": "started_at",
          "batches": "batch", "exclusions": "id", "events": "id"}
# The tables a store made by an older flexflip may lack, read as empty.
_ADDED_TABLES = {"exclusions": ["id", "trial_index", "action", "reason", "who", "at"], "events": ["id", "line"]}


def read_tables(ref: SharedRun, *tables: str) -> dict[str, Any]:
    """Tables of a shared run as DataFrames (the `run` column dropped), from one snapshot of the
    store: `trials` (as committed, run order), `attempts`, `plan`, `workers`, `batches`,
    `exclusions`, `events`."""
    import pandas as pd

    conn = connect(ref.url)
    frames = {}
    try:
        if not _has_schema(conn):
            raise StoreError(f"no run named {ref.name!r} in the store (it holds no flexflip runs)")
        with conn.transaction():
            conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY")
            _run_row(conn, ref.name)
            for table in tables:
                if table in _ADDED_TABLES and not conn.execute("SELECT to_regclass(%s) IS NOT NULL",
                                                               (f"flexflip_{table}",)).fetchone()[0]:
                    frames[table] = pd.DataFrame(columns=_ADDED_TABLES[table])
                    continue
                cur = conn.execute(f"SELECT * FROM flexflip_{table} WHERE run = %s ORDER BY {_ORDER[table]}", (ref.name,))
                frames[table] = pd.DataFrame(cur.fetchall(), columns=[d.name for d in cur.description]).drop(
                    columns=["run", "committed_at"], errors="ignore")
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()
    return frames


def read_table(ref: SharedRun, table: str):
    """One table of a shared run as a DataFrame (`read_tables`)."""
    return read_tables(ref, table)[table]


def read_shared_trials(ref: SharedRun):
    """The trial rows as the analyses read them: run order, `flexflip exclude`'s exclusions applied."""
    from flexflip_cli.exclusions import apply_exclusions, fold_exclusions

    frames = read_tables(ref, "trials", "exclusions")
    excl = frames["exclusions"]
    return apply_exclusions(frames["trials"], fold_exclusions(
        excl[["trial_index", "action", "reason", "who", "at"]].itertuples(index=False, name=None)))


def _active_exclusions(conn, run: str) -> dict[int, dict[str, str]]:
    from flexflip_cli.exclusions import fold_exclusions

    if not conn.execute("SELECT to_regclass('flexflip_exclusions') IS NOT NULL").fetchone()[0]:
        return {}
    return fold_exclusions(conn.execute(
        "SELECT trial_index, action, reason, who, at FROM flexflip_exclusions WHERE run = %s ORDER BY id", (run,)))


def read_shared_status(ref: SharedRun) -> dict[str, Any]:
    """Progress of a shared run in one snapshot: totals, claims, and one entry per rig (worker)."""
    conn = connect(ref.url)
    try:
        if not _has_schema(conn):
            raise StoreError(f"no run named {ref.name!r} in the store (it holds no flexflip runs)")
        with conn.transaction():
            conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY")
            manifest = _run_row(conn, ref.name)
            design_open = conn.execute("SELECT design_open FROM flexflip_runs WHERE run = %s", (ref.name,)).fetchone()[0]
            states = dict(conn.execute(
                "SELECT state, COUNT(*) FROM flexflip_plan WHERE run = %s GROUP BY state", (ref.name,)).fetchall())
            outcomes = dict(conn.execute(
                "SELECT outcome, COUNT(*) FROM flexflip_trials WHERE run = %s GROUP BY outcome", (ref.name,)).fetchall())
            excluded = _active_exclusions(conn, ref.name)
            if excluded:  # trials excluded after the fact count as excluded, as in a run directory's status
                for outcome, n in conn.execute(
                        "SELECT outcome, COUNT(*) FROM flexflip_trials WHERE run = %s AND trial_index = ANY(%s)"
                        " GROUP BY outcome", (ref.name, sorted(excluded))).fetchall():
                    outcomes[outcome] -= n
                    outcomes["excluded"] = outcomes.get("excluded", 0) + n
            retried = conn.execute(
                "SELECT COUNT(*) FROM flexflip_attempts WHERE run = %s AND outcome = 'fault'", (ref.name,)).fetchone()[0]
            sentinel_rows = conn.execute(
                "SELECT trial_index, success FROM flexflip_trials WHERE run = %s AND sentinel = 1"
                " AND outcome IN ('success', 'failure') ORDER BY trial_index", (ref.name,)).fetchall() \
                if isinstance(manifest.get("sentinel"), dict) and _has_column(conn, "flexflip_trials", "sentinel") else []
            workers = conn.execute(
                """
                SELECT w.worker, w.rig_profile, w.rig_profile_hash, w.rig_host, w.status, w.current_trial,
                       w.rig_time_s, EXTRACT(EPOCH FROM now() - w.last_seen), COALESCE(w.lease_s, 0),
                       COUNT(t.trial_index), COUNT(t.trial_index) FILTER (WHERE t.outcome = 'success'),
                       COUNT(t.trial_index) FILTER (WHERE t.outcome IN ('success', 'failure')),
                       COUNT(t.trial_index) FILTER (WHERE t.outcome = 'fault')
                FROM flexflip_workers w LEFT JOIN flexflip_trials t ON t.run = w.run AND t.worker = w.worker
                WHERE w.run = %s GROUP BY w.run, w.worker ORDER BY w.started_at
                """, (ref.name,)).fetchall()
            pushed = conn.execute(
                "SELECT rig_profile, rig_host, COUNT(*), COUNT(*) FILTER (WHERE outcome = 'success'),"
                " COUNT(*) FILTER (WHERE outcome IN ('success', 'failure')), COUNT(*) FILTER (WHERE outcome = 'fault')"
                " FROM flexflip_trials WHERE run = %s AND worker IS NULL GROUP BY 1, 2", (ref.name,)).fetchall()
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()
    planned = int(sum(states.values()))
    done = int(states.get("done", 0))
    rigs = []
    for w in workers:
        silent_s, lease = float(w[7]), float(w[8])
        status = w[4]
        if status in ("running", STOPPING) and lease and silent_s > lease:
            status = "lost"  # no heartbeat for a whole lease: the process is gone
        rigs.append({
            "worker": w[0], "rig_profile": w[1], "rig_profile_hash": w[2], "rig_host": w[3], "state": status,
            "current_trial": w[5], "rig_time_s": float(w[6] or 0.0), "last_seen_s": round(silent_s, 1),
            "trials": int(w[9]), "successes": int(w[10]), "counted": int(w[11]), "faults": int(w[12]),
        })
    for p in pushed:
        rigs.append({
            "worker": None, "rig_profile": p[0], "rig_profile_hash": None, "rig_host": p[1], "state": "pushed",
            "current_trial": None, "rig_time_s": None, "last_seen_s": None,
            "trials": int(p[2]), "successes": int(p[3]), "counted": int(p[4]), "faults": int(p[5]),
        })
    sentinel = None
    if isinstance(manifest.get("sentinel"), dict):  # the one chart of every rig's sentinel trials
        from flexflip_cli.sentinel import SentinelMonitor, SentinelSpec

        sentinel = SentinelMonitor.replay(SentinelSpec.from_mapping(manifest["sentinel"]),
                                          [(int(i), bool(v)) for i, v in sentinel_rows]).summary()
    running = any(r["state"] in ("running", STOPPING) for r in rigs)
    if done == planned and planned and not design_open:
        state = "finished"
    elif running:
        state = "running"
    elif done == 0 and not rigs:
        state = "created"
    else:
        state = "stopped"
    return {
        "run": ref.name, "store": redact(ref.url), "label": manifest.get("label") or "", "state": state,
        "planned": planned, "done": done, "claimed": int(states.get("claimed", 0)), "queued": int(states.get("queued", 0)),
        "successes": int(outcomes.get("success", 0)), "failures": int(outcomes.get("failure", 0)),
        "faults": int(outcomes.get("fault", 0)) + int(retried), "excluded": int(outcomes.get("excluded", 0)),
        "design_open": bool(design_open), "rigs": rigs, "sentinel": sentinel,
    }


def format_shared_status(st: dict[str, Any]) -> str:
    pct = 100.0 * st["done"] / st["planned"] if st["planned"] else 0.0
    counted = st["successes"] + st["failures"]
    rate = f"{100.0 * st['successes'] / counted:.1f} %" if counted else "–"
    lines = [
        f"run       {st['run']} @ {st['store']}  [{st['label'] or st['run']}]  status: {st['state']}",
        f"progress  {st['done']}/{st['planned']} trials ({pct:.1f} %), {st['claimed']} claimed, {st['queued']} queued",
        f"success   {st['successes']}/{counted} counted ({rate})   faults {st['faults']}   excluded {st['excluded']}",
    ]
    if st.get("sentinel"):
        from flexflip_cli.sentinel import format_summary

        lines.append(format_summary(st["sentinel"]))
    lines.append(f"rigs      {len(st['rigs'])}")
    for r in st["rigs"]:
        rate = f"{100.0 * r['successes'] / r['counted']:.1f} %" if r["counted"] else "–"
        current = f"trial {r['current_trial']}" if r["current_trial"] is not None else "idle"
        who = r["worker"] or "(pushed)"
        lines.append(
            f"  {r['rig_profile']}@{r['rig_host']}  {r['state']:<9} {r['trials']} trials, success "
            f"{r['successes']}/{r['counted']} ({rate}), faults {r['faults']}, {current}  [{who}]"
        )
    return "\n".join(lines)


# --- pull and push -----------------------------------------------------------------------


def pull_run(ref: SharedRun, out) -> Any:
    """Write the shared run as an ordinary run directory, atomically: the manifest, and a SQLite
    journal with every row the store holds of the run (plan with its batches and sentinel trials,
    trials, attempts, decisions, exclusions) and its events as `events.jsonl`."""
    import shutil
    import sqlite3
    import tempfile
    from pathlib import Path

    from flexflip_cli.events import EVENTS_FILE
    from flexflip_cli.exclusions import CREATE_TABLE as CREATE_EXCLUSIONS
    from flexflip_cli.stores.sqlite import JOURNAL, RunStore, utc_now

    out = Path(out)
    if out.exists():
        raise StoreError(f"{out} already exists; pull writes a new run directory")
    manifest = read_shared_manifest(ref)
    f = read_tables(ref, "plan", "trials", "attempts", "batches", "exclusions", "events")
    plan_df = f["plan"] if "sentinel" in f["plan"].columns else f["plan"].assign(sentinel=0)  # an older store's
    plan = [_planned([_plain(v) for v in r]) for r in plan_df[list(_PLAN_COLUMNS)].itertuples(index=False, name=None)]
    trials = _without_empty(f["trials"], ("worker",))
    attempts = _without_empty(f["attempts"].drop(columns=["id"]), ("worker", *RIG_COLUMNS))
    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".pull", dir=parent))
    try:
        manifest = {k: v for k, v in manifest.items() if k not in ("store", "run")}
        local = {**manifest, "pulled_from": {"store": redact(ref.url), "run": ref.name, "pulled_at": utc_now()}}
        store = RunStore.create(tmp_root / "run", local, plan, sync="normal")
        store.close()
        conn = sqlite3.connect(tmp_root / "run" / JOURNAL)
        try:
            _copy_frame(conn, "trials", trials)
            _copy_frame(conn, "attempts", attempts)
            conn.executemany("INSERT INTO batches (batch, n_trials_before, created_at, decision) VALUES (?, ?, ?, ?)",
                             [(int(b.batch), int(b.n_trials_before), b.created_at,
                               b.decision_text if isinstance(getattr(b, "decision_text", None), str) else json.dumps(b.decision))
                              for b in f["batches"].itertuples()])
            if len(f["exclusions"]):
                conn.execute(CREATE_EXCLUSIONS)
                conn.executemany("INSERT INTO exclusions (trial_index, action, reason, who, at) VALUES (?, ?, ?, ?, ?)",
                                 [(int(e.trial_index), e.action, e.reason, e.who, e.at) for e in f["exclusions"].itertuples()])
            status = "finished" if len(trials) == len(plan) else "stopped"
            conn.executemany("INSERT OR REPLACE INTO state VALUES (?, ?)",
                             [("status", status), ("current_trial", ""), ("updated_at", utc_now()),
                              ("rig_time_s", f"{float(trials['duration_s'].fillna(0).sum()):.3f}")])
            conn.commit()
        finally:
            conn.close()
        if len(f["events"]):
            # Each stored line keeps its own end, so the file comes back byte for byte.
            (tmp_root / "run" / EVENTS_FILE).write_text("".join(f["events"]["line"]), encoding="utf-8")
        os.rename(tmp_root / "run", out)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return out


def _without_empty(df, columns: tuple[str, ...]):
    """`df` without those of `columns` that hold no value (a store's columns a run directory lacks:
    a pushed run's rows have no worker, so its pull has no worker column, as before the push)."""
    return df.drop(columns=[c for c in columns if c in df.columns and df[c].isna().all()])


def _add_columns(conn, table: str, columns: dict[str, str]) -> None:
    have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
    for name, kind in columns.items():
        if name not in have:
            conn.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")


def _copy_frame(conn, table: str, df) -> None:
    """Insert a DataFrame's rows into a SQLite table, adding the columns the journal lacks."""
    import pandas as pd

    kinds = {c: ("REAL" if pd.api.types.is_float_dtype(df[c]) else "INTEGER" if pd.api.types.is_integer_dtype(df[c])
                 else "TEXT") for c in df.columns}
    _add_columns(conn, table, kinds)
    rows = [tuple(_plain(v) for v in rec) for rec in df.itertuples(index=False, name=None)]
    cols = ", ".join(df.columns)
    conn.executemany(f"INSERT INTO {table} ({cols}) VALUES ({', '.join('?' * len(df.columns))})", rows)


def push_run(run_dir, ref: SharedRun) -> int:
    """Upload a local run as a new shared run, in one transaction: manifest, plan (batches and
    sentinel trials), trials, attempts, decisions, exclusions and events; returns its trial rows."""
    import fcntl
    from pathlib import Path

    import pandas as pd

    from flexflip_cli.analysis.journal import connect_readonly
    from flexflip_cli.events import EVENTS_FILE
    from flexflip_cli.stores.sqlite import JOURNAL, read_manifest, utc_now

    check_run_name(ref.name)
    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    fd = os.open(run_dir / ".lock", os.O_RDONLY | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(f"{run_dir} is in use by a sweep; push it when the sweep has stopped") from None
        sq = connect_readonly(run_dir / JOURNAL)
        try:
            sq.execute("BEGIN")  # every table from one committed state
            tables = {r[0] for r in sq.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            plan = pd.read_sql_query("SELECT * FROM plan ORDER BY trial_index", sq)
            trials = pd.read_sql_query("SELECT * FROM trials ORDER BY trial_index", sq)
            attempts = pd.read_sql_query("SELECT * FROM attempts ORDER BY id", sq)
            state = {r[0]: r[1] for r in sq.execute("SELECT key, value FROM state")}
            batches = sq.execute("SELECT batch, n_trials_before, created_at, decision FROM batches ORDER BY batch"
                                 ).fetchall() if "batches" in tables else []
            exclusions = sq.execute("SELECT trial_index, action, reason, who, at FROM exclusions ORDER BY id"
                                    ).fetchall() if "exclusions" in tables else []
        finally:
            sq.close()
        events_path = run_dir / EVENTS_FILE
        # Each line with its own end (a torn last line has none); a NUL, which a kill can leave and
        # PostgreSQL text cannot hold, is replaced.
        text = events_path.read_bytes().decode("utf-8", "replace").replace("\x00", "\ufffd") if events_path.is_file() else ""
        events = text.splitlines(keepends=True)
    finally:
        os.close(fd)
    rig = RigIdentity.of(manifest.get("profile") or {}, manifest.get("host"))
    for column, value in zip(RIG_COLUMNS, rig.values()):
        if column not in trials.columns:
            trials[column] = value
        trials[column] = trials[column].where(trials[column].notna(), value)
    cols = list(TRIAL_COLUMNS + RIG_COLUMNS + ("sentinel",))
    for column in cols:  # a journal no sweep opened since these columns came
        if column not in trials.columns:
            trials[column] = 0 if column == "sentinel" else None
    for column in ("batch", "sentinel"):
        if column not in plan.columns:
            plan[column] = 0 if column == "sentinel" else None
    # A NULL makes pandas read an integer column as floats; COPY wants `1`, not `1.0`.
    for column in ("trial_index", "config_index", "repeat", "success", "attempt", "batch", "sentinel"):
        trials[column] = trials[column].astype("Int64")
    current = state.get("current_trial", "")
    done = set(trials["trial_index"].astype(int).tolist())
    if current and int(current) not in done:
        attempts = pd.concat([attempts, pd.DataFrame([{
            "trial_index": int(current), "attempt": 0, "outcome": "aborted",
            "reason": "the sweep process ended during this trial", "started_at": utc_now(), "duration_s": 0.0}])])
    planned = [_planned([_plain(v) for v in r]) for r in plan[list(_PLAN_COLUMNS)].itertuples(index=False, name=None)]
    conn = connect(ref.url)
    try:
        ensure_schema(conn)
        with conn.transaction():
            _refuse_taken(conn, ref.name, "choose another --run")
            full = {**manifest, "store": "postgresql", "run": ref.name,
                    "pushed_from": {"path": str(run_dir.resolve()), "pushed_at": utc_now()}}
            conn.execute("INSERT INTO flexflip_runs (run, manifest) VALUES (%s, %s)", (ref.name, json.dumps(full, default=str)))
            _insert_plan(conn, ref.name, planned, None, done)
            with conn.cursor().copy(f"COPY flexflip_trials (run, {', '.join(cols)}) FROM STDIN") as copy:
                for rec in trials[cols].itertuples(index=False, name=None):
                    copy.write_row((ref.name, *(_plain(v) for v in rec)))
            a_cols = ["trial_index", "attempt", "outcome", "reason", "started_at", "duration_s"]
            with conn.cursor().copy(
                f"COPY flexflip_attempts (run, {', '.join(a_cols)}, rig_profile, rig_profile_hash, rig_host) FROM STDIN"
            ) as copy:
                for rec in attempts[a_cols].itertuples(index=False, name=None):
                    copy.write_row((ref.name, *(_plain(v) for v in rec), *rig.values()))
            conn.cursor().executemany(
                "INSERT INTO flexflip_batches (run, batch, n_trials_before, created_at, decision, decision_text)"
                " VALUES (%s, %s, %s, %s, %s, %s)", [(ref.name, *b, b[3]) for b in batches])
            conn.cursor().executemany(
                "INSERT INTO flexflip_exclusions (run, trial_index, action, reason, who, at) VALUES (%s, %s, %s, %s, %s, %s)",
                [(ref.name, *e) for e in exclusions])
            conn.cursor().executemany("INSERT INTO flexflip_events (run, line) VALUES (%s, %s)",
                                      [(ref.name, line) for line in events])
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()
    return len(trials)


def _plain(v: Any) -> Any:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    try:
        import pandas as pd

        if pd.isna(v):
            return None
    except (TypeError, ValueError):
        pass
    return v.item() if hasattr(v, "item") else v
