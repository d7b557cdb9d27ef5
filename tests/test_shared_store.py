"""Shared runs on a real (throwaway) PostgreSQL server: workers, leases, outages, bad input.

The server is started once per session (tests/conftest.py `pg_server`); the outage test starts
its own, since it stops it. Workers are real `flexflip worker` processes on mock profiles that
differ in name (so each trial row says which rig ran it) and in their surrogate's peak.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

psycopg = pytest.importorskip("psycopg")

from flexflip_cli import sweeps  # noqa: E402
from flexflip_cli.analysis.load import load_trials  # noqa: E402
from flexflip_cli.errors import ClaimLost, StoreError  # noqa: E402
from flexflip_cli.grid import AxisRange, GridSpec  # noqa: E402
from flexflip_cli.profile import load_profile  # noqa: E402
from flexflip_cli.shared_store import SharedRun, SharedRunStore, append_plan, create_shared_run, set_design_open  # noqa: E402
from flexflip_cli.shared_store import pull_run as sweeps_pull  # noqa: E402
from flexflip_cli.store import RigIdentity, TrialRow  # noqa: E402
from tests.helpers import MOCK_PROFILE, ROOT, flexflip  # noqa: E402


def rig_profile(tmp_path: Path, name: str, *, lease_s: float = 1.5, peak: float | None = None,
                min_tcp_height_mm: float | None = None) -> Path:
    """A mock profile named `name`, with a short lease (and optionally other limits or peak)."""
    text = MOCK_PROFILE.read_text()
    text = re.sub(r'^name = "mock"', f'name = "{name}"', text, flags=re.M)
    text = re.sub(r"^(max_consecutive_faults = \d+)", rf"\1\nlease_s = {lease_s}", text, flags=re.M)
    if peak is not None:
        text = re.sub(r"^peak_success = [0-9.]+", f"peak_success = {peak}", text, flags=re.M)
    if min_tcp_height_mm is not None:
        text = re.sub(r"^min_tcp_height_mm = [0-9.]+", f"min_tcp_height_mm = {min_tcp_height_mm}", text, flags=re.M)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def new_run(url: str, grid: GridSpec, *, seed: int = 0) -> SharedRun:
    ref = SharedRun(url, f"test-{uuid.uuid4().hex[:10]}")
    trials, manifest = sweeps.plan_run(load_profile(), grid, "random", seed)
    create_shared_run(ref, manifest, trials)
    return ref


def query(url: str, sql: str, *params):
    with psycopg.connect(url, autocommit=True) as conn:
        cur = conn.execute(sql, params)
        return cur.fetchall() if cur.description else []


def start_worker(url: str, run: str, profile: Path, *, factor: float = 0.0) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(
        [sys.executable, "-m", "flexflip_cli", "worker", "--store", url, "--run", run, "--profile", str(profile),
         "--no-progress", "--real-time-factor", str(factor)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def worker_id(url: str, run: str, pid: int, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rows = query(url, "SELECT worker FROM flexflip_workers WHERE run = %s AND pid = %s", run, pid)
        if rows:
            return rows[0][0]
        time.sleep(0.05)
    raise AssertionError(f"worker pid {pid} never registered")


def committed_by(url: str, run: str, worker: str) -> int:
    return query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s AND worker = %s", run, worker)[0][0]


def wait_for(predicate, timeout_s: float = 120.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def kill_mid_trial(url: str, run: str, proc: subprocess.Popen, worker: str) -> int:
    """SIGKILL the worker while it holds a claim; the trial index it held."""
    for _ in range(200):
        os.kill(proc.pid, signal.SIGSTOP)  # frozen: its claim cannot change while we look
        held = query(url, "SELECT trial_index FROM flexflip_plan WHERE run = %s AND owner = %s AND state = 'claimed'",
                     run, worker)
        if held:
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=30)
            return held[0][0]
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.01)
    raise AssertionError("the worker never held a claim")


def assert_each_planned_trial_once(url: str, run: str) -> None:
    planned = {r[0] for r in query(url, "SELECT trial_index FROM flexflip_plan WHERE run = %s", run)}
    rows = [r[0] for r in query(url, "SELECT trial_index FROM flexflip_trials WHERE run = %s", run)]
    assert len(rows) == len(set(rows)), "a trial was committed twice"
    assert set(rows) == planned, f"{len(planned - set(rows))} planned trial(s) never committed"
    df = load_trials(SharedRun(url, run))
    assert sorted(df["trial_index"]) == sorted(planned)
    assert query(url, "SELECT COUNT(*) FROM flexflip_plan WHERE run = %s AND state <> 'done'", run)[0][0] == 0


def three_workers_scenario(url: str, tmp_path: Path, grid: GridSpec, factor: float) -> None:
    ref = new_run(url, grid)
    profiles = {name: rig_profile(tmp_path, name, peak=peak) for name, peak in (("rigA", 0.97), ("rigB", 0.9), ("rigC", 0.8))}
    procs = {name: start_worker(url, ref.name, p, factor=factor) for name, p in profiles.items()}
    ids = {name: worker_id(url, ref.name, proc.pid) for name, proc in procs.items()}

    wait_for(lambda: committed_by(url, ref.name, ids["rigC"]) >= 5, what="rigC's first trials")
    killed_trial = kill_mid_trial(url, ref.name, procs["rigC"], ids["rigC"])
    assert procs["rigC"].returncode == -signal.SIGKILL

    wait_for(lambda: committed_by(url, ref.name, ids["rigB"]) >= 5, what="rigB's first trials")
    procs["rigB"].send_signal(signal.SIGINT)
    out, err = procs["rigB"].communicate(timeout=120)
    assert procs["rigB"].returncode == 130, err
    assert "stopped" in err
    restarted = start_worker(url, ref.name, profiles["rigB"], factor=factor)

    for proc in (procs["rigA"], restarted):
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-2000:]

    assert_each_planned_trial_once(url, ref.name)
    # The killed worker's trial: its abandoned attempt recorded, then run by another worker.
    aborted = query(url, "SELECT worker, reason FROM flexflip_attempts WHERE run = %s AND trial_index = %s"
                    " AND outcome = 'aborted'", ref.name, killed_trial)
    assert any(w == ids["rigC"] and "lease" in reason and "expired" in reason for w, reason in aborted), aborted
    by = query(url, "SELECT worker, rig_profile FROM flexflip_trials WHERE run = %s AND trial_index = %s", ref.name, killed_trial)
    assert by[0][0] != ids["rigC"] and by[0][1] in ("rigA", "rigB")
    # Each row names its rig; the stopped rigB did not leave a claim behind.
    rigs = dict(query(url, "SELECT rig_profile, COUNT(*) FROM flexflip_trials WHERE run = %s GROUP BY 1", ref.name))
    assert set(rigs) == {"rigA", "rigB", "rigC"}
    hashes = query(url, "SELECT COUNT(DISTINCT rig_profile_hash) FROM flexflip_trials WHERE run = %s", ref.name)[0][0]
    assert hashes == 3


@pytest.mark.slow
def test_three_workers_one_killed_one_interrupted_every_trial_committed_once(pg_server, tmp_path):
    three_workers_scenario(pg_server.url, tmp_path, GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 2),
                                                             AxisRange(0, 12, 3), 4), factor=0.02)


@pytest.mark.slow
def test_three_workers_on_the_paper_grid(pg_server, tmp_path):
    three_workers_scenario(pg_server.url, tmp_path, GridSpec.paper(), factor=0.0005)
    assert GridSpec.paper().n_trials == 9100


# --- leases and the guarded commit, in process --------------------------------------------


def _store(url: str, ref: SharedRun, name: str, tmp_path: Path, lease_s: float = 30.0) -> SharedRunStore:
    prof = load_profile(rig_profile(tmp_path, name))
    store = SharedRunStore(ref, RigIdentity.of(prof.data), lease_s)
    store.register()
    return store


def _row(t, outcome: str = "success") -> TrialRow:
    return TrialRow(t, outcome, None, None, "2026-01-01T00:00:00.000+00:00", 1.0, 0.01, 1)


def test_a_worker_whose_lease_was_taken_over_cannot_commit(pg_server, tmp_path):
    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 121, 1), AxisRange(0, 0, 1), 1))
    a, b = _store(url, ref, "a", tmp_path), _store(url, ref, "b", tmp_path)
    try:
        t = next(iter(a.remaining_trials(a.plan(), set())))
        a.begin_trial(t.trial_index, 0.0)
        # a's heartbeat stops reaching the store; its lease runs out.
        query(url, "UPDATE flexflip_plan SET lease_expires_at = now() - interval '1 s' WHERE run = %s AND trial_index = %s",
              ref.name, t.trial_index)
        b._last_reap = 0.0
        taken = next(iter(b.remaining_trials(b.plan(), set())))
        assert taken.trial_index == t.trial_index
        with pytest.raises(ClaimLost):
            a.record_trial(_row(t, "failure"), 1.0)
        b.begin_trial(taken.trial_index, 0.0)
        b.record_trial(_row(taken), 1.0)
    finally:
        a.close()
        b.close()
    rows = query(url, "SELECT worker, outcome FROM flexflip_trials WHERE run = %s AND trial_index = %s", ref.name, t.trial_index)
    assert rows == [(b.worker, "success")]
    attempts = query(url, "SELECT worker, outcome, reason FROM flexflip_attempts WHERE run = %s", ref.name)
    assert [(w, o) for w, o, _ in attempts] == [(a.worker, "aborted")]
    assert "lease of worker" in attempts[0][2]


def test_a_stopped_worker_gives_its_unstarted_claim_back(pg_server, tmp_path):
    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 122, 1), AxisRange(0, 0, 1), 1))
    a = _store(url, ref, "a", tmp_path)
    t = next(iter(a.remaining_trials(a.plan(), set())))
    a.close()
    state = query(url, "SELECT state, owner FROM flexflip_plan WHERE run = %s AND trial_index = %s", ref.name, t.trial_index)
    assert state == [("queued", None)]
    assert query(url, "SELECT COUNT(*) FROM flexflip_attempts WHERE run = %s", ref.name)[0][0] == 0


def test_batches_appended_while_the_design_is_open_are_worked(pg_server, tmp_path):
    """Ready for adaptive sweeps: a batch number per planned trial, batches appended to a live run."""
    from flexflip_cli.grid import PlannedTrial
    from flexflip_cli.shared_worker import open_worker, run_worker

    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 123, 1), AxisRange(0, 1, 1), 1))
    set_design_open(ref, True)
    prof = load_profile(rig_profile(tmp_path, "rigA"))
    store = open_worker(ref, prof, notify=lambda m: None)
    results = []
    worker = threading.Thread(target=lambda: results.append(run_worker(store, prof, sweeps.build_rig(prof, 1),
                                                                       notify=lambda m: None)))
    worker.start()
    wait_for(lambda: query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s", ref.name)[0][0] == 8,
             what="the first batch")
    assert worker.is_alive(), "a worker must wait for more batches while the design is open"
    batch = [PlannedTrial(8 + i, 100 + i, 0, 70.0, 125.0 + i, 5.0) for i in range(3)]
    append_plan(ref, batch, 1)
    # The planner's call, as on the SQLite store: trials and decision in one transaction.
    planner = SharedRunStore(ref, RigIdentity.of(prof.data), 30.0)
    try:
        assert len(planner.judged_trials()) == 8
        assert planner.append_batch(2, [PlannedTrial(11, 200, 0, 50.0, 121.0, 2.0)], {"why": "test", "n": 1})
        # Another worker planning batch 2 too: its append is dropped, the first one's kept.
        assert not planner.append_batch(2, [PlannedTrial(12, 201, 0, 50.0, 122.0, 2.0)], {"why": "again"})
        with pytest.raises(StoreError):  # a new batch reusing a planned trial index is refused
            planner.append_batch(3, [PlannedTrial(11, 202, 0, 50.0, 123.0, 2.0)], {"why": "clash"})
        assert planner.batches() == [{"why": "test", "n": 1, "planned_by": planner.worker}]
    finally:
        planner.close()
    set_design_open(ref, False)
    worker.join(timeout=120)
    assert not worker.is_alive() and results[0].status == "finished"
    got = query(url, "SELECT trial_index, batch FROM flexflip_trials WHERE run = %s AND batch > 0 ORDER BY 1", ref.name)
    assert got == [(8, 1), (9, 1), (10, 1), (11, 2)]
    assert_each_planned_trial_once(url, ref.name)
    # pull keeps the batches: the plan's batch numbers and the design's decisions.
    import sqlite3

    out = sweeps_pull(ref, tmp_path / "pulled")
    conn = sqlite3.connect(out / "trials.sqlite")
    import json

    assert [json.loads(r[0])["why"] for r in conn.execute("SELECT decision FROM batches")] == ["test"]
    assert conn.execute("SELECT COUNT(*) FROM plan WHERE batch = 1").fetchone()[0] == 3
    conn.close()


def test_a_batch_outside_a_rigs_limits_is_left_in_the_queue_for_another_rig(pg_server, tmp_path):
    from flexflip_cli.grid import PlannedTrial
    from flexflip_cli.shared_store import read_shared_status
    from flexflip_cli.shared_worker import open_worker, run_worker

    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(60, 60, 1), AxisRange(126, 127, 1), AxisRange(0, 0, 1), 1))
    # Appended after the plan was made: z = 121 mm is below a TCP height of 124 mm.
    append_plan(ref, [PlannedTrial(2, 50, 0, 60.0, 121.0, 0.0), PlannedTrial(3, 51, 0, 60.0, 128.0, 0.0)], 1)
    strict = load_profile(rig_profile(tmp_path, "strict", min_tcp_height_mm=124.0))
    messages: list[str] = []
    with pytest.raises(Exception, match="limit violation"):
        open_worker(ref, strict, notify=messages.append)  # the whole plan is checked on joining
    query(url, "DELETE FROM flexflip_plan WHERE run = %s AND trial_index = 2", ref.name)
    store = open_worker(ref, strict, notify=messages.append)
    append_plan(ref, [PlannedTrial(4, 52, 0, 60.0, 121.0, 0.0)], 2)
    result = run_worker(store, strict, sweeps.build_rig(strict, 0), notify=messages.append)
    assert result.done == 3 and result.total == 4
    assert any("trial 4 is outside this rig's limits" in m for m in messages)
    st = read_shared_status(ref)
    assert st["queued"] == 1 and st["claimed"] == 0 and st["state"] != "finished"
    # A rig whose limits allow it finishes the run.
    lenient = load_profile(rig_profile(tmp_path, "lenient"))
    run_worker(open_worker(ref, lenient, notify=messages.append), lenient, sweeps.build_rig(lenient, 1),
               notify=messages.append)
    assert_each_planned_trial_once(url, ref.name)
    assert query(url, "SELECT rig_profile FROM flexflip_trials WHERE run = %s AND trial_index = 4", ref.name) == [("lenient",)]


# --- an adaptive design on a shared run: whichever worker's queue runs dry plans the next batch


ADAPTIVE_GRID = GridSpec(AxisRange(50, 70, 10), AxisRange(120, 132, 4), AxisRange(0, 20, 2), 1)


def new_adaptive_run(url: str, *, seed: int = 3, max_trials: int = 70, batch: int = 10) -> tuple[SharedRun, object]:
    from flexflip_cli.adaptive.planner import AdaptiveSettings

    settings = AdaptiveSettings(max_trials=max_trials, batch=batch)
    ref = SharedRun(url, f"adaptive-{uuid.uuid4().hex[:10]}")
    create_shared_run(ref, sweeps.adaptive_manifest(load_profile(), ADAPTIVE_GRID, settings, seed), [])
    return ref, settings


def test_two_workers_share_an_adaptive_design_each_batch_planned_once_as_the_journal_implies(pg_server, tmp_path):
    """Two rigs work one adaptive run (real `flexflip worker` processes, paced so both take part):
    every batch is planned once, by either of them, and is the batch the design gives for the
    trials judged before it (replayed here from the store), so no worker's view can fork it."""
    import numpy as np

    from flexflip_cli.adaptive.planner import candidates_for, decide

    url = pg_server.url
    ref, settings = new_adaptive_run(url)
    profiles = {name: rig_profile(tmp_path, name, peak=0.95) for name in ("rigA", "rigB")}
    first = start_worker(url, ref.name, profiles["rigA"], factor=0.01)
    worker_id(url, ref.name, first.pid)
    # rigA waits (frozen) until rigB has joined, so both take part however slow rigB's start-up;
    # a claim rigA held meanwhile expires and goes to rigB, as any stalled rig's would.
    os.kill(first.pid, signal.SIGSTOP)
    try:
        second = start_worker(url, ref.name, profiles["rigB"], factor=0.01)
        worker_id(url, ref.name, second.pid)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    printed = {}
    for proc in (first, second):
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-2000:]
        worker = re.match(r"worker +(\S+) ", err).group(1)
        printed[worker] = err
    assert_each_planned_trial_once(url, ref.name)
    n_planned = query(url, "SELECT COUNT(*) FROM flexflip_plan WHERE run = %s", ref.name)[0][0]
    for err in printed.values():  # each says the run's own total, whoever planned its batches
        assert f"finished: {n_planned}/{n_planned} trials of the run done" in err, err
    rigs = dict(query(url, "SELECT rig_profile, COUNT(*) FROM flexflip_trials WHERE run = %s GROUP BY 1", ref.name))
    assert set(rigs) == {"rigA", "rigB"}, rigs
    workers = {w for (w,) in query(url, "SELECT worker FROM flexflip_workers WHERE run = %s", ref.name)}

    store = SharedRunStore(ref, RigIdentity.of(load_profile().data), 30.0)
    try:
        decisions, plan = store.batches(), store.plan()
    finally:
        store.close()
    # What the planner of batch k saw: every judged trial of the batches before it (faults left out).
    judged = np.asarray(query(url, "SELECT x_mm, z_mm, theta_deg, success, batch FROM flexflip_trials"
                                   " WHERE run = %s AND success IS NOT NULL ORDER BY trial_index", ref.name), float)
    outcomes = dict(query(url, "SELECT outcome, COUNT(*) FROM flexflip_trials WHERE run = %s GROUP BY 1", ref.name))
    assert [d["batch"] for d in decisions] == list(range(len(decisions))), "a batch number missing or twice"
    assert decisions[-1]["stop"] and not any(d["stop"] for d in decisions[:-1])
    # The journal says who planned each batch, and that worker printed the decision.
    assert workers == set(printed)
    for d in decisions:
        planner = d.pop("planned_by")
        assert re.search(rf"^batch +{d['batch']}: ", printed[planner], re.M), (d["batch"], planner)
    assert len(plan) <= settings.max_trials
    per_batch = [sum(1 for t in plan if t.batch == d["batch"]) for d in decisions]
    assert per_batch == [d["n_chosen"] for d in decisions]
    assert [d["n_trials_before"] for d in decisions] == [sum(per_batch[:k]) for k in range(len(decisions))]
    # Replay: batch k from the judged trials of the batches before it.
    cand = candidates_for(ADAPTIVE_GRID)
    for k, recorded in enumerate(decisions):
        before = judged[judged[:, 4] < k, :4]
        previous = decisions[k - 1]["law"] if k else None
        again = decide(settings, cand, before, recorded["n_trials_before"], k, 3, previous)
        assert [[float(v) for v in cand.configs[i]] for i in again.configs] == recorded["configs"], (k, outcomes)
        assert again.stop == recorded["stop"]


@pytest.mark.slow
def test_sweep_adaptive_on_a_store_then_status_fit_and_figures(pg_server, tmp_path):
    url = pg_server.url
    name = f"cli-adaptive-{uuid.uuid4().hex[:8]}"
    grid = ["--x", "50:70:10", "--z", "120:132:4", "--theta", "0:20:2"]
    r = flexflip("sweep", "--adaptive", "--store", url, "--run", name, "--profile", rig_profile(tmp_path, "rigA"),
                 *grid, "--batch", "10", "--max-trials", "50", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "adaptive, at most 50 trials" in r.stderr and "batch   1:" in r.stderr
    n = query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s", name)[0][0]
    assert 20 <= n <= 50
    assert query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s AND batch IS NULL", name)[0][0] == 0
    st = flexflip("status", "--store", url, "--run", name)
    assert st.returncode == 0 and "status: finished" in st.stdout
    fit = flexflip("fit", "--store", url, "--run", name, "--plot", tmp_path / "fig", "--json")
    assert fit.returncode == 0, fit.stderr
    assert {p.stem for p in (tmp_path / "fig").glob("*.png")} >= {"adaptive_trials_by_batch", "adaptive_half_widths"}


@pytest.mark.slow
def test_bad_adaptive_store_input_exits_2_and_writes_nothing(pg_server, tmp_path):
    url = pg_server.url
    ref, _ = new_adaptive_run(url)
    before = _tables(url)
    for args in (["--order", "random"], ["--batch", "10", "--max-trials", "5"], ["--target-slope", "0"],
                 ["--z", "126:126:1"]):
        r = flexflip("sweep", "--adaptive", "--store", url, "--run", "never-made", *args, "--no-progress")
        assert r.returncode == 2, (args, r.stderr)
        _one_error_line(r)
    # A rig whose limits refuse some candidate of the design's grid cannot join it: later
    # batches may choose any of them (z = 120 mm is below a TCP height of 124 mm).
    strict = rig_profile(tmp_path, "strict", min_tcp_height_mm=124.0)
    r = flexflip("worker", "--store", url, "--run", ref.name, "--profile", strict, "--no-progress")
    assert r.returncode == 2 and "limit violation" in _one_error_line(r)
    assert _tables(url) == before


@pytest.mark.slow
def test_calibrate_model_fits_a_shared_run_as_it_fits_the_run_pulled_from_the_store(pg_server, tmp_path):
    from tests.helpers import PAPER_PROFILE

    url, name = pg_server.url, f"mech-{uuid.uuid4().hex[:8]}"
    grid = ["--x", "40:80:20", "--z", "127", "--theta", "6", "--repeats", "4"]
    r = flexflip("sweep", "--store", url, "--run", name, "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model",
                 "mechanics", *grid, "--no-progress")
    assert r.returncode == 0, r.stderr
    # 12 trials leave parameters unidentified: --force writes the copies all the same.
    fit = ["--profile", PAPER_PROFILE, "--json", "--n-boot", "100", "--force"]
    shared = flexflip("calibrate-model", "--store", url, "--run", name, "--out", tmp_path / "a.toml", *fit)
    assert shared.returncode == 0, shared.stderr
    assert flexflip("pull", "--store", url, "--run", name, "--out", tmp_path / "pulled").returncode == 0
    local = flexflip("calibrate-model", tmp_path / "pulled", "--out", tmp_path / "b.toml", *fit)
    assert local.returncode == 0, local.stderr
    a, b = json.loads(shared.stdout), json.loads(local.stdout)
    assert a["n_trials"] == b["n_trials"] == 12 and a["params"] == b["params"] and a["gof"] == b["gof"]
    assert a["run"] == str(SharedRun(url, name)) and name in (tmp_path / "a.toml").read_text()
    # RUN or --store/--run, one of them.
    for args in ([], [tmp_path / "pulled", "--store", url, "--run", name]):
        r = flexflip("calibrate-model", *args, "--out", tmp_path / "c.toml", "--profile", PAPER_PROFILE)
        assert r.returncode == 2 and "--store" in _one_error_line(r) and not (tmp_path / "c.toml").exists()


# --- the server goes away mid-sweep -----------------------------------------------------


class RecordingRig:
    """Wraps a mock rig's arm and regulators: every call with its wall time, for the outage test."""

    def __init__(self, rig) -> None:
        self.log: list[tuple[float, str, tuple]] = []
        self.rig = rig
        for name in ("arm", "regulators"):
            setattr(rig, name, _Recorder(getattr(rig, name), name, self.log))


class _Recorder:
    def __init__(self, inner, name, log) -> None:
        self._inner, self._name, self._log = inner, name, log

    def __getattr__(self, attr):
        target = getattr(self._inner, attr)
        if not callable(target):
            return target

        def call(*args, **kwargs):
            self._log.append((time.monotonic(), f"{self._name}.{attr}", args))
            return target(*args, **kwargs)

        return call


def test_server_stopped_mid_sweep_no_row_lost_or_doubled_rigs_made_safe(tmp_path):
    from tests.pgserver import find_pg_bin, start_server, stop_server

    from flexflip_cli.shared_worker import open_worker, run_worker

    if find_pg_bin() is None:
        pytest.skip("PostgreSQL's initdb/pg_ctl are not installed (apt-get install postgresql-15)")
    server = start_server()
    try:
        url = server.url
        ref = new_run(url, GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 2), AxisRange(0, 12, 4), 3))
        other = start_worker(url, ref.name, rig_profile(tmp_path, "rigB", lease_s=3.0), factor=0.02)
        prof = load_profile(rig_profile(tmp_path, "rigA", lease_s=3.0))
        store = open_worker(ref, prof, notify=lambda m: None)
        messages: list[str] = []
        recorded = RecordingRig(sweeps.build_rig(prof, 3))
        results = []
        thread = threading.Thread(target=lambda: results.append(
            run_worker(store, prof, recorded.rig, notify=messages.append, real_time_factor=0.02)))
        thread.start()
        other_id = worker_id(url, ref.name, other.pid)
        wait_for(lambda: committed_by(url, ref.name, other_id) >= 10 and committed_by(url, ref.name, store.worker) >= 10,
                 what="both rigs at work before the outage")
        t_down = time.monotonic()
        server.stop("fast")
        time.sleep(4.0)
        t_up = time.monotonic()
        server.start()
        thread.join(timeout=300)
        out, err = other.communicate(timeout=300)
        assert not thread.is_alive() and results and results[0].status == "finished"
        assert other.returncode == 0, err[-2000:]
        assert_each_planned_trial_once(url, ref.name)

        # This rig: made safe (arm stopped, both regulators vented) after the store went away,
        # and no motion or pressure commanded from then until the store was back.
        log = recorded.log
        after = [(t, name, args) for t, name, args in log if t_down <= t <= t_up]
        safe_at = [t for t, name, _ in after if name == "regulators.vent"]
        stop_at = [t for t, name, _ in after if name == "arm.stop"]
        assert safe_at and stop_at, "the rig was not made safe while the store was gone"
        made_safe = max(min(safe_at), min(stop_at))
        commanded = [(name, args) for t, name, args in after if t > made_safe and
                     (name == "arm.move_to" or (name == "regulators.set_pressure" and args[1] > 0))]
        assert commanded == [], commanded
        assert any("lost the run store" in m and "rig made safe" in m for m in messages)
        assert any("back" in m for m in messages)
        # The other rig (a process) said the same on its stderr.
        assert "rig made safe" in err and "the run store is back" in err
    finally:
        stop_server(server)


# --- bad input: one line, the documented exit code, nothing written -----------------------


def _one_error_line(result) -> str:
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_unreachable_store_exits_3_with_one_line(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed_port = s.getsockname()[1]
    r = flexflip("worker", "--store", f"postgresql://u@127.0.0.1:{closed_port}/db", "--run", "x", timeout=120)
    assert r.returncode == 3
    assert "cannot reach the run store" in _one_error_line(r)


def test_a_store_that_accepts_but_never_answers_exits_3_at_the_connect_timeout(tmp_path):
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(8)
    try:
        port = silent.getsockname()[1]
        r = flexflip("status", "--store", f"postgresql://u@127.0.0.1:{port}/db", "--run", "x", timeout=120)
    finally:
        silent.close()
    assert r.returncode == 3
    assert "cannot reach the run store" in _one_error_line(r)


@pytest.mark.parametrize("url", ["mysql://u@localhost:5432/db", "postgresql://u@localhost:5432", "postgresql://u@:5432/db",
                                 "postgresql://u@localhost:port/db", "localhost:5432/db"])
def test_malformed_url_exits_2(url):
    r = flexflip("worker", "--store", url, "--run", "x")
    assert r.returncode == 2
    assert "--store" in _one_error_line(r)


def _tables(url: str) -> dict[str, int]:
    return {t: query(url, f"SELECT COUNT(*) FROM flexflip_{t}")[0][0] for t in ("runs", "plan", "trials", "attempts", "workers")}


def test_unknown_run_exits_2_and_writes_nothing(pg_server):
    new_run(pg_server.url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 120, 1), AxisRange(0, 0, 1), 1))
    before = _tables(pg_server.url)
    for args in (["worker"], ["status"], ["fit"], ["pull", "--out", "/tmp/never-written-pull"]):
        r = flexflip(*args, "--store", pg_server.url, "--run", "no-such-run")
        assert r.returncode == 2, (args, r.stderr)
        assert "no run named 'no-such-run'" in _one_error_line(r)
    assert _tables(pg_server.url) == before
    assert not Path("/tmp/never-written-pull").exists()


def test_unknown_database_exits_3_and_writes_nothing(pg_server, tmp_path):
    """A server that answers but holds no such database: the store cannot be reached (exit 3,
    as README's exit codes say), for every command that takes --store; nothing is created."""
    url = pg_server.url.rsplit("/", 1)[0] + "/no_such_db"
    out = tmp_path / "never-written-pull"
    for args in (["worker", "--run", "x"], ["status", "--run", "x"], ["fit", "--run", "x"], ["runs"],
                 ["pull", "--run", "x", "--out", out], ["sweep", "--run", "x", "--no-progress"]):
        r = flexflip(*args, "--store", url)
        assert r.returncode == 3, (args, r.stderr)
        line = _one_error_line(r)
        assert "cannot reach the run store" in line and 'database "no_such_db" does not exist' in line, line
    assert not out.exists()
    assert query(pg_server.url, "SELECT COUNT(*) FROM pg_database WHERE datname = 'no_such_db'")[0][0] == 0


def test_a_profile_whose_limits_refuse_part_of_the_plan_exits_2_and_writes_nothing(pg_server, tmp_path):
    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(40, 80, 20), AxisRange(116, 135, 1), AxisRange(0, 12, 6), 1))
    strict = rig_profile(tmp_path, "strict", min_tcp_height_mm=125.0)
    before = _tables(url)
    r = flexflip("worker", "--store", url, "--run", ref.name, "--profile", strict)
    assert r.returncode == 2
    assert "limit violation" in _one_error_line(r)
    # sweep --store with that profile: the run is not created either.
    r = flexflip("sweep", "--store", url, "--run", "strict-run", "--profile", strict, "--z", "116:135:1", "--no-progress")
    assert r.returncode == 2
    assert "limit violation" in _one_error_line(r)
    assert _tables(url) == before


def test_sweep_store_refuses_an_existing_run_name(pg_server):
    ref = new_run(pg_server.url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 120, 1), AxisRange(0, 0, 1), 1))
    before = _tables(pg_server.url)
    r = flexflip("sweep", "--store", pg_server.url, "--run", ref.name, "--no-progress")
    assert r.returncode == 2
    assert "already holds a run" in _one_error_line(r)
    assert _tables(pg_server.url) == before


# --- the analysis commands, pull and push -------------------------------------------------


@pytest.mark.slow
def test_sweep_store_then_analysis_pull_and_push_round_trip(pg_server, tmp_path):
    url = pg_server.url
    name = f"cli-{uuid.uuid4().hex[:8]}"
    # θ every 2°: each worker draws its own outcomes (its seed includes its id); with θ every 4°,
    # 4 mock seeds in 30 left too few feasible cells for a fit, with every 2° none in 90.
    grid = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:2", "--repeats", "2"]
    r = flexflip("sweep", "--store", url, "--run", name, "--profile", rig_profile(tmp_path, "rigA"), *grid, "--no-progress",
                 "--json")
    assert r.returncode == 0, r.stderr
    ended = json.loads(r.stdout)  # as a run directory's sweep --json
    assert (ended["run"], ended["status"], ended["done"], ended["total"]) == (str(SharedRun(url, name)), "finished", 168, 168)
    shared = load_trials(SharedRun(url, name))
    assert len(shared) == 168 and set(shared["rig_profile"]) == {"rigA"}
    assert sum(ended["counts"].values()) == 168 and ended["counts"]["success"] == int((shared["outcome"] == "success").sum())

    st = flexflip("status", "--store", url, "--run", name)
    assert st.returncode == 0 and "status: finished" in st.stdout and "168/168" in st.stdout and "rigA@" in st.stdout
    listed = flexflip("runs", "--store", url, "--json")
    assert listed.returncode == 0, listed.stderr
    mine = next(r for r in json.loads(listed.stdout) if r["name"] == name)
    assert (mine["state"], mine["done"], mine["planned"], mine["kind"], mine["rigs"]) == ("finished", 168, 168, "grid", 1)
    assert mine["source"] == "mock surrogate"
    line = next(x for x in flexflip("runs", "--store", url).stdout.splitlines() if x.startswith(f"{name} "))
    assert line.split()[:4] == [name, "finished", "168/168", "grid"] and "s ago (1 rig)" in line
    st = flexflip("status", "--store", url, "--run", name, "--json")
    assert st.returncode == 0, st.stderr
    doc = json.loads(st.stdout)  # one JSON object, as for a run directory
    assert (doc["state"], doc["done"], doc["planned"]) == ("finished", 168, 168)
    assert [r["rig_profile"] for r in doc["rigs"]] == ["rigA"]
    fit = flexflip("fit", "--store", url, "--run", name, "--json")
    assert fit.returncode == 0, fit.stderr

    out = tmp_path / "pulled"
    assert flexflip("pull", "--store", url, "--run", name, "--out", out).returncode == 0
    pulled = load_trials(out)
    columns = [c for c in pulled.columns if c not in ("worker", "batch", "sentinel")]  # the store's extra columns
    pd.testing.assert_frame_equal(pulled[columns].reset_index(drop=True), shared[columns].reset_index(drop=True),
                                  check_dtype=False)
    assert flexflip("fit", out, "--json").stdout == fit.stdout
    again = flexflip("pull", "--store", url, "--run", name, "--out", out)
    assert again.returncode == 2 and "already exists" in again.stderr

    csv = tmp_path / "t.csv"
    assert flexflip("export", "--store", url, "--run", name, "--csv", csv).returncode == 0
    assert len(csv.read_text().splitlines()) == 169

    pushed = f"{name}-copy"
    assert flexflip("push", out, "--store", url, "--run", pushed).returncode == 0
    assert flexflip("fit", "--store", url, "--run", pushed, "--json").stdout == fit.stdout


def test_push_a_partial_local_run_and_finish_it_with_a_worker(pg_server, tmp_path):
    url = pg_server.url
    prof = load_profile(rig_profile(tmp_path, "local"))
    grid = GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), 2)
    store = sweeps.create_run(tmp_path / "local", prof, grid, "random", 0)
    store.close()
    # Run only part of it: stop after 20 trials, as a first Ctrl-C would.
    store, prof = sweeps.open_run(tmp_path / "local")
    from flexflip_cli.runner import StopControl

    control = StopControl(notify=lambda m: None)
    seen = []

    def on_progress(p):
        seen.append(p.done)
        if p.done >= 20:
            control.request_stop()

    result = sweeps.run_stored(store, prof, control=control, on_progress=on_progress)
    assert result.status == "stopped" and result.done == 20
    local = load_trials(tmp_path / "local")
    assert set(local["rig_profile"]) == {"local"}

    name = f"pushed-{uuid.uuid4().hex[:8]}"
    r = flexflip("push", tmp_path / "local", "--store", url, "--run", name)
    assert r.returncode == 0, r.stderr
    r = flexflip("worker", "--store", url, "--run", name, "--profile", rig_profile(tmp_path, "rigB"), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert_each_planned_trial_once(url, name)
    df = load_trials(SharedRun(url, name))
    assert (df["rig_profile"] == "local").sum() == 20 and (df["rig_profile"] == "rigB").sum() == 76
    kept = df[df["rig_profile"] == "local"].drop(columns=["worker", "batch"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(kept, local.reset_index(drop=True)[kept.columns], check_dtype=False)


# --- a law: whatever the interleaving, one committed row per planned trial ---------------


OPS = st.lists(st.tuples(st.sampled_from(["claim", "begin", "commit", "expire", "fault"]), st.integers(0, 2)),
               min_size=1, max_size=40)


@given(ops=OPS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_interleaving_of_claims_commits_and_expired_leases_commits_each_trial_once(pg_server, tmp_path, ops):
    url = pg_server.url
    ref = new_run(url, GridSpec(AxisRange(60, 60, 1), AxisRange(120, 125, 1), AxisRange(0, 0, 1), 1))
    prof = load_profile()
    workers = [SharedRunStore(ref, RigIdentity.of(prof.data, f"host{i}"), 30.0) for i in range(3)]
    held: dict[int, object] = {}
    commits_by_owner = 0
    try:
        for op, i in ops:
            w = workers[i]
            owner_before = None
            if i in held:
                owner_before = query(url, "SELECT owner FROM flexflip_plan WHERE run = %s AND trial_index = %s",
                                     ref.name, held[i].trial_index)[0][0]
            if op == "claim" and i not in held:
                w._last_reap = 0.0
                t = w._claim_next()
                if t is not None:
                    held[i] = t
            elif op == "begin" and i in held:
                try:
                    w.begin_trial(held[i].trial_index, 0.0)
                except ClaimLost:
                    assert owner_before != w.worker
                    del held[i]
            elif op == "fault" and i in held:
                w.record_attempt(held[i].trial_index, 1, "fault", "injected", "2026-01-01T00:00:00.000+00:00", 1.0)
            elif op == "commit" and i in held:
                try:
                    w.record_trial(_row(held[i]), 1.0)
                    assert owner_before == w.worker
                    commits_by_owner += 1
                except ClaimLost:
                    assert owner_before != w.worker
                del held[i]
            elif op == "expire" and i in held:
                query(url, "UPDATE flexflip_plan SET lease_expires_at = now() - interval '1 s'"
                      " WHERE run = %s AND owner = %s", ref.name, w.worker)
        # The workers die where they are (no release); their leases run out; a new worker drains the run.
        for w in workers:
            w.conn.close()
        query(url, "UPDATE flexflip_plan SET lease_expires_at = now() - interval '1 s' WHERE run = %s AND state = 'claimed'",
              ref.name)
        n_dead_claims = len(held)
        drain = SharedRunStore(ref, RigIdentity.of(prof.data, "drain"), 30.0)
        try:
            for t in drain.remaining_trials(drain.plan(), set()):
                drain.begin_trial(t.trial_index, 0.0)
                drain.record_trial(_row(t), 1.0)
        finally:
            drain.close()
    finally:
        for w in workers:
            if not w.conn.closed:
                w.conn.close()
    aborted = query(url, "SELECT COUNT(*) FROM flexflip_attempts WHERE run = %s AND outcome = 'aborted'", ref.name)[0][0]
    assert aborted >= n_dead_claims
    assert_each_planned_trial_once(url, ref.name)
    n_rows = query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s", ref.name)[0][0]
    assert n_rows == 6 and commits_by_owner <= 6
