"""push then pull: a run comes back equal in every row, on a real (throwaway) PostgreSQL server.

The property test builds run directories with every kind of row — ordinary and sentinel trials,
successes, failures, faulted attempts and final faults, trials excluded (and included again),
adaptive batches with their decisions, events, a trial in flight — pushes each to the store and
pulls it back, and compares the journals table by table, and what the readers make of the store
with what they make of the run directory. The CLI test does the same through `flexflip` with a
sentinel sweep: `fit`, `rates` and `status` on `--store` give the run directory's answers.
"""

from __future__ import annotations

import json
import sqlite3
import uuid
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

psycopg = pytest.importorskip("psycopg")

from flexflip_cli import sweeps  # noqa: E402
from flexflip_cli.analysis.load import counted_trials, load_trials  # noqa: E402
from flexflip_cli.analysis.status import read_status  # noqa: E402
from flexflip_cli.grid import AxisRange, GridSpec, PlannedTrial  # noqa: E402
from flexflip_cli.profile import load_profile  # noqa: E402
from flexflip_cli.shared_store import SharedRun, SharedRunStore, pull_run, push_run, read_shared_status  # noqa: E402
from flexflip_cli.store import RigIdentity, RunStore, TrialRow, exclude_trials  # noqa: E402
from tests.helpers import flexflip  # noqa: E402

GRID = GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), 1)

# One trial of a generated run: what became of it, whether it is a sentinel trial, its batch
# (0: planned at creation; 1, 2: appended as adaptive batches), faulted attempts before its end,
# and whether it is excluded (1), excluded then included again (2), or neither (0).
TRIAL = st.fixed_dictionaries({
    "outcome": st.sampled_from(["success", "failure", "fault", "not run"]),
    "sentinel": st.booleans(),
    "batch": st.sampled_from([0, 0, 1, 2]),
    "faults": st.integers(0, 2),
    "excluded": st.sampled_from([0, 0, 1, 2]),
    "duration_s": st.floats(0.0, 1e4, allow_nan=False),
    "evidence": st.one_of(st.none(), st.dictionaries(st.sampled_from(["tip_px", "score", "é"]),
                                                     st.floats(-1e6, 1e6, allow_nan=False), max_size=3)),
})
RUNS = st.fixed_dictionaries({
    "trials": st.lists(TRIAL, min_size=1, max_size=14),
    "adaptive": st.booleans(),
    "in_flight": st.booleans(),
    "events": st.lists(st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00\n\r"),
                               max_size=30), max_size=4),
    "torn_event": st.booleans(),
})


def build_run(path: Path, spec: dict) -> None:
    """A run directory holding the rows `spec` asks for, written through the run store."""
    trials_spec = sorted(spec["trials"], key=lambda t: t["batch"])  # batches follow the plan made at creation
    plan = [PlannedTrial(i, -1 if t["sentinel"] else i, i, 40.0 + 20 * (i % 3), 120.0 + 4 * (i % 4), 4.0 * (i % 4),
                         (t["batch"] or None) if not spec["adaptive"] else t["batch"] + 1, sentinel=t["sentinel"])
            for i, t in enumerate(trials_spec)]
    _, manifest = sweeps.plan_run(load_profile(), GRID, "random", 0)
    first = [t for t, s in zip(plan, trials_spec) if s["batch"] == 0]
    store = RunStore.create(path, manifest, first, sync="normal")
    try:
        for number in (1, 2):
            batch = [t for t, s in zip(plan, trials_spec) if s["batch"] == number]
            if batch:
                store.append_batch(number + int(spec["adaptive"]), batch,
                                   {"batch": number, "chosen": [t.config_index for t in batch], "why": "test ≠ ascii",
                                    "half_width": [0.1, 1e-20, 12345.678]})
        store.remaining_trials(store.plan(), set())
        for t, s in zip(plan, trials_spec):
            if s["outcome"] == "not run":
                continue
            store.begin_trial(t.trial_index, 0.0)
            for a in range(s["faults"]):
                store.record_attempt(t.trial_index, a + 1, "fault", f"injected {a}", "2026-01-01T00:00:00.000+00:00", 0.5)
            outcome = s["outcome"]
            row = TrialRow(t, outcome, "no_contact" if outcome == "failure" else None,
                           "arm fault" if outcome == "fault" else None, "2026-01-01T00:00:01.250+00:00",
                           s["duration_s"], 0.001, s["faults"] + 1, (1.5, -2.25, 130.0) if outcome != "fault" else None,
                           0.3, None, {"move": 1.25, "flex": 2.5}, s["evidence"])
            store.record_trial(row, 10.0)
        not_run = [t for t, s in zip(plan, trials_spec) if s["outcome"] == "not run"]
        if spec["in_flight"] and not_run:
            store.set_status("running", current_trial=not_run[0].trial_index)
        else:
            store.set_status("stopped", current_trial="")
    finally:
        store.close()
    run = {t.trial_index for t, s in zip(plan, trials_spec) if s["outcome"] != "not run"}
    once = [t.trial_index for t, s in zip(plan, trials_spec) if s["excluded"] and t.trial_index in run]
    if once:
        exclude_trials(path, once, "strip slipped")
    again = [t.trial_index for t, s in zip(plan, trials_spec) if s["excluded"] == 2 and t.trial_index in run]
    if again:
        exclude_trials(path, again, "", undo=True)
    lines = [json.dumps({"event": "note", "text": e}, ensure_ascii=False) + "\n" for e in spec["events"]]
    if spec["torn_event"] and lines:
        lines[-1] = lines[-1][:-3]  # a kill mid-write
    if lines:
        (path / "events.jsonl").write_text("".join(lines), encoding="utf-8")


def journal(path: Path) -> dict[str, list[tuple]]:
    """Every table a run's journal holds that push and pull carry, as rows."""
    conn = sqlite3.connect(path / "trials.sqlite")
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        out = {}
        for table, order in (("plan", "trial_index"), ("trials", "trial_index"), ("batches", "batch"),
                             ("exclusions", "id")):
            if table not in tables:
                out[table] = []
                continue
            cur = conn.execute(f"SELECT * FROM {table} ORDER BY {order}")
            columns = [d[0] for d in cur.description]
            out[table] = [dict(zip(columns, r)) for r in cur.fetchall()]
        cur = conn.execute("SELECT trial_index, attempt, outcome, reason, started_at, duration_s FROM attempts ORDER BY id")
        out["attempts"] = cur.fetchall()
        return out
    finally:
        conn.close()


def _frame(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=["worker"], errors="ignore").reset_index(drop=True)


@given(spec=RUNS)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_push_then_pull_gives_back_every_row(pg_server, tmp_path, spec):
    case = tmp_path / uuid.uuid4().hex[:8]
    case.mkdir()
    build_run(case / "local", spec)
    ref = SharedRun(pg_server.url, f"rt-{uuid.uuid4().hex[:10]}")
    n = push_run(case / "local", ref)
    before = journal(case / "local")
    assert n == len(before["trials"])
    pull_run(ref, case / "pulled")
    after = journal(case / "pulled")

    for table in ("plan", "trials", "batches", "exclusions"):
        assert after[table] == before[table], table
    # A trial the sweep was in when it stopped comes back with its abandoned attempt recorded.
    in_flight = [a for a in after["attempts"] if a[2] == "aborted"]
    assert after["attempts"][:len(before["attempts"])] == before["attempts"]
    assert len(after["attempts"]) == len(before["attempts"]) + len(in_flight) and len(in_flight) <= 1
    events = case / "local" / "events.jsonl"
    assert (case / "pulled" / "events.jsonl").exists() == events.exists()
    if events.exists():
        assert (case / "pulled" / "events.jsonl").read_bytes() == events.read_bytes()

    # What the readers see: the store reads as the run directory, sentinel and exclusions included.
    local, shared, pulled = load_trials(case / "local"), load_trials(ref), load_trials(case / "pulled")
    pd.testing.assert_frame_equal(_frame(shared)[local.columns], local, check_dtype=False)
    pd.testing.assert_frame_equal(pulled, local)
    counted = counted_trials(local)
    assert not counted["sentinel"].astype(bool).any()
    pd.testing.assert_frame_equal(_frame(counted_trials(shared))[local.columns], counted.reset_index(drop=True),
                                  check_dtype=False)
    st_local, st_shared = read_status(case / "local"), read_shared_status(ref)
    assert (st_shared["successes"], st_shared["failures"], st_shared["excluded"], st_shared["done"], st_shared["planned"]) \
        == (st_local.successes, st_local.failures, st_local.excluded, st_local.done, st_local.planned)
    assert st_shared["faults"] == st_local.faults


def test_a_worker_commits_sentinel_trials_as_sentinel_and_leaves_them_out_of_the_design(pg_server, tmp_path):
    from flexflip_cli.sentinel import SentinelSpec, insert_sentinels
    from flexflip_cli.shared_store import create_shared_run

    ref = SharedRun(pg_server.url, f"sent-{uuid.uuid4().hex[:8]}")
    trials, manifest = sweeps.plan_run(load_profile(), GRID, "random", 0)
    plan = insert_sentinels(trials[:6], SentinelSpec(60.0, 124.0, 4.0, every=3))
    create_shared_run(ref, manifest, plan)
    store = SharedRunStore(ref, RigIdentity.of(load_profile().data, "h"), 30.0)
    try:
        assert [t.sentinel for t in store.plan()] == [t.sentinel for t in plan]
        for t in store.remaining_trials(store.plan(), set()):
            store.begin_trial(t.trial_index, 0.0)
            store.record_trial(TrialRow(t, "success" if t.trial_index % 2 else "failure", None, None,
                                        "2026-01-01T00:00:00.000+00:00", 1.0, 0.0, 1), 1.0)
        sentinels = [t.trial_index for t in plan if t.sentinel]
        assert [i for i, _ in store.sentinel_history()] == sentinels
        assert len(store.judged_trials()) == len(plan) - len(sentinels)
    finally:
        store.close()
    df = load_trials(ref)
    assert df.loc[df["sentinel"] == 1, "trial_index"].tolist() == sentinels
    assert len(counted_trials(df)) == len(plan) - len(sentinels)


def test_a_store_made_before_the_sentinel_columns_is_read_and_then_given_them(pg_server, tmp_path):
    """An older flexflip's store: its runs read as before (no sentinel trial, nothing excluded),
    and the first worker or push adds the columns and tables, without touching the rows."""

    dbname = f"old_{uuid.uuid4().hex[:8]}"
    pg_server.create_database(dbname)
    url = pg_server.url.rsplit("/", 1)[0] + f"/{dbname}"
    from flexflip_cli import shared_store

    old_schema = (shared_store._SCHEMA.replace(", sentinel INTEGER NOT NULL DEFAULT 0 CHECK (sentinel IN (0, 1))", "")
                  .replace("    sentinel INTEGER DEFAULT 0 CHECK (sentinel IN (0, 1)),\n", "")
                  .replace(" decision_text TEXT,", "").replace("batch INTEGER DEFAULT 0,", "batch INTEGER NOT NULL DEFAULT 0,"))
    old_schema = old_schema[:old_schema.index("CREATE TABLE IF NOT EXISTS flexflip_exclusions")] + \
        old_schema[old_schema.index("CREATE TABLE IF NOT EXISTS flexflip_workers"):]
    assert "sentinel" not in old_schema and "flexflip_events" not in old_schema
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(old_schema)
        conn.execute("INSERT INTO flexflip_runs (run, manifest) VALUES ('old', %s)",
                     (json.dumps({**sweeps.plan_run(load_profile(), GRID, "random", 0)[1], "n_trials": 2}),))
        conn.execute("INSERT INTO flexflip_plan (run, trial_index, config_index, repeat, x_mm, z_mm, theta_deg, state)"
                     " VALUES ('old', 0, 0, 0, 60, 124, 4, 'done'), ('old', 1, 1, 0, 60, 128, 4, 'queued')")
        conn.execute("INSERT INTO flexflip_trials (run, trial_index, config_index, repeat, x_mm, z_mm, theta_deg, outcome,"
                     " success, started_at, attempt) VALUES ('old', 0, 0, 0, 60, 124, 4, 'success', 1, 'then', 1)")
    ref = SharedRun(url, "old")
    df = load_trials(ref)
    assert len(counted_trials(df)) == 1 and "sentinel" not in df.columns
    assert read_shared_status(ref)["successes"] == 1
    pull_run(ref, tmp_path / "pulled-old")
    assert len(load_trials(tmp_path / "pulled-old")) == 1
    store = SharedRunStore(ref, RigIdentity.of(load_profile().data, "h"), 30.0)  # migrates
    try:
        t = next(iter(store.remaining_trials(store.plan(), set())))
        store.begin_trial(t.trial_index, 0.0)
        store.record_trial(TrialRow(t, "failure", None, None, "now", 1.0, 0.0, 1), 1.0)
    finally:
        store.close()
    df = load_trials(ref)
    assert df["sentinel"].tolist() == [0, 0] and df["outcome"].tolist() == ["success", "failure"]


def test_sentinel_sweep_with_exclusions_fit_rates_status_on_the_store_equal_the_run_directory(pg_server, tmp_path):
    url = pg_server.url
    run = tmp_path / "local"
    r = flexflip("sweep", "--out", run, "--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:2", "--repeats", "2",
                 "--sentinel", "60,124,6", "--sentinel-every", "10", "--no-progress", timeout=600)
    assert r.returncode == 0, r.stderr
    df = load_trials(run)
    n_sentinel = int(df["sentinel"].sum())
    assert n_sentinel > 10
    assert flexflip("exclude", run, "--trial", "3", "--trial", "7", "--reason", "strip slipped").returncode == 0
    name = f"sentinel-{uuid.uuid4().hex[:8]}"
    r = flexflip("push", run, "--store", url, "--run", name)
    assert r.returncode == 0, r.stderr
    for command in (["fit", "--json"], ["rates", "--json"]):
        here = flexflip(*command[:1], run, *command[1:])
        there = flexflip(*command, "--store", url, "--run", name)
        assert here.returncode == 0 and there.returncode == 0, there.stderr
        assert there.stdout == here.stdout, command
        assert there.stderr == here.stderr, command  # the exclusion note too
    doc = json.loads(flexflip("status", "--store", url, "--run", name, "--json").stdout)
    local = json.loads(flexflip("status", run, "--json").stdout)
    for key in ("successes", "failures", "excluded", "done", "planned"):
        assert doc[key] == local[key], key
    out = tmp_path / "pulled"
    assert flexflip("pull", "--store", url, "--run", name, "--out", out).returncode == 0
    assert flexflip("fit", out, "--json").stdout == flexflip("fit", run, "--json").stdout
    assert int(load_trials(out)["sentinel"].sum()) == n_sentinel


def test_a_shared_sentinel_sweep_on_a_worn_rig_alarms_on_the_stores_chart(pg_server, tmp_path):
    """`sweep --store --sentinel`: the sentinel trials are planned into the shared run, the worker
    watches the store's chart and stops at its alarm (exit 3, one alarm line); `status --store`
    shows the chart, and the pulled run's own status replays the same one."""
    from tests.test_sentinel import GRID as WORN_GRID, drift_profile

    url, name = pg_server.url, f"worn-{uuid.uuid4().hex[:8]}"
    profile = drift_profile(tmp_path, after=100, peak=0.3, over=50)
    r = flexflip("sweep", "--store", url, "--run", name, "--profile", profile, "--no-progress", *WORN_GRID,
                 "--sentinel", "60,127,6.2", "--sentinel-every", "5", "--sentinel-baseline", "0.96", timeout=600)
    assert r.returncode == 3, r.stderr
    alarms = [ln for ln in r.stderr.splitlines() if "sentinel alarm" in ln]
    assert len(alarms) == 1 and alarms[0].startswith("flexflip: sentinel alarm at trial ")
    assert "start the worker again" in alarms[0]
    first = int(alarms[0].split("at trial ")[1].split(":")[0])
    assert first > 100  # not before the wear starts
    doc = json.loads(flexflip("status", "--store", url, "--run", name, "--json").stdout)
    assert doc["sentinel"]["alarms"] == 1 and doc["done"] < doc["planned"]
    assert "sentinel  x 60 z 127 θ 6.2:" in flexflip("status", "--store", url, "--run", name).stdout
    df = load_trials(SharedRun(url, name))
    assert df["sentinel"].sum() >= first // 6 and df.loc[df["sentinel"] == 1, "x_mm"].eq(60.0).all()
    out = tmp_path / "pulled"
    assert flexflip("pull", "--store", url, "--run", name, "--out", out).returncode == 0
    local = json.loads(flexflip("status", out, "--json").stdout)
    for key in ("n", "successes", "alarms", "cusum", "baseline"):
        assert local["sentinel"][key] == doc["sentinel"][key], key
