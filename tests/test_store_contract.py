"""The run-store contract (flexflip_cli/stores/protocol.py), held against both stores.

Every test takes `new_store`: it creates a run through `stores.create_store` in a run directory
(SQLite) or in a shared store on the tests' throwaway PostgreSQL server, and opens it; the test
then uses only the interface's methods, so what passes here holds for the runner on either.
"""

from __future__ import annotations

import time
import uuid

import pytest

from flexflip_cli import stores, sweeps
from flexflip_cli.grid import AxisRange, GridSpec, PlannedTrial
from flexflip_cli.profile import load_profile
from flexflip_cli.stores.protocol import RunJournal
from flexflip_cli.stores.sqlite import TrialRow

GRID = GridSpec(AxisRange(40, 80, 20), AxisRange(120, 128, 4), AxisRange(0, 4, 4), 1)


@pytest.fixture(params=["sqlite", "postgres"])
def new_store(request, tmp_path):
    """`new_store(plan)`: a new run holding `plan`, open; closed after the test."""
    opened = []

    def make(plan: list[PlannedTrial]):
        _, manifest = sweeps.plan_run(load_profile(), GRID, "random", 0)
        if request.param == "sqlite":
            where = tmp_path / f"run-{len(opened)}"
        else:
            pytest.importorskip("psycopg")
            from flexflip_cli.stores.postgres import SharedRun

            where = SharedRun(request.getfixturevalue("pg_server").url, f"contract-{uuid.uuid4().hex[:10]}")
        store = stores.create_store(where, manifest, plan, sync="normal")
        opened.append(store)
        return store

    def reopen(store):
        """Close `store` (as a sweep that stopped) and open its run again (as the next sweep)."""
        opened.remove(store)
        store.close()
        again = stores.open_store(store.path, sync="normal")
        opened.append(again)
        return again

    make.reopen = reopen
    yield make
    for store in opened:
        store.close()


def planned(n: int, *, start: int = 0, batch: int | None = None, sentinel_every: int = 0) -> list[PlannedTrial]:
    return [PlannedTrial(i, -1 if sentinel_every and i % sentinel_every == 0 else i, 0, 40.0 + i, 120.0 + i % 3,
                         float(i % 2), batch, sentinel=bool(sentinel_every and i % sentinel_every == 0))
            for i in range(start, start + n)]


def row(t: PlannedTrial, outcome: str = "success") -> TrialRow:
    return TrialRow(t, outcome, "no_contact" if outcome == "failure" else None, None,
                    "2026-01-01T00:00:00.000+00:00", 2.5, 0.01, 1)


def run_all(store, outcomes=lambda t: "success") -> list[int]:
    """Claim, mark and commit every trial the store hands out; the indices in the order run."""
    ran = []
    for t in store.remaining_trials(store.plan(), store.done_indices()):
        store.begin_trial(t.trial_index, 0.0)
        store.record_trial(row(t, outcomes(t)), 1.0)
        ran.append(t.trial_index)
    return ran


def test_both_stores_are_run_journals(new_store):
    assert isinstance(new_store([]), RunJournal)


def test_create_then_plan_gives_the_plan_back_with_batches_and_sentinel_trials(new_store):
    plan = planned(7, sentinel_every=3)
    store = new_store(plan)
    assert store.plan() == plan
    assert store.done_indices() == set() and store.counts() == {} and store.batches() == []


def test_claim_hands_out_each_trial_once_in_run_order_and_commits_are_read_back(new_store):
    plan = planned(6)
    store = new_store(plan)
    assert run_all(store, lambda t: "failure" if t.trial_index % 2 else "success") == list(range(6))
    assert store.done_indices() == set(range(6))
    assert store.counts() == {"success": 3, "failure": 3}
    assert list(store.remaining_trials(store.plan(), store.done_indices())) == []
    df = store.read_trials()
    assert df["trial_index"].tolist() == list(range(6)) and df["outcome"].tolist() == ["success", "failure"] * 3
    assert df["duration_s"].tolist() == [2.5] * 6


def test_judged_trials_leave_out_sentinel_trials_and_faults_the_history_holds_the_sentinel(new_store):
    plan = planned(6, sentinel_every=3)  # trials 0 and 3 are the sentinel's
    store = new_store(plan)
    run_all(store, lambda t: "fault" if t.trial_index == 4 else "failure" if t.trial_index == 3 else "success")
    judged = store.judged_trials()
    assert [tuple(j) for j in judged] == [(t.x_mm, t.z_mm, t.theta_deg, 1) for t in plan if t.trial_index in (1, 2, 5)]
    assert store.sentinel_history() == [(0, True), (3, False)]
    assert store.read_trials()["sentinel"].tolist() == [1, 0, 0, 1, 0, 0]


def test_append_batch_adds_its_trials_and_decision_once(new_store):
    store = new_store([])
    first = planned(3, batch=1)
    assert store.append_batch(1, first, {"batch": 1, "why": "first"}) is True
    # The same batch number again (a second planner, or a replay): refused, nothing written.
    assert store.append_batch(1, planned(3, start=3, batch=1), {"batch": 1, "why": "again"}) is False
    assert store.plan() == first
    assert [d["why"] for d in store.batches()] == ["first"]
    assert run_all(store) == [0, 1, 2]
    second = planned(2, start=3, batch=2)
    assert store.append_batch(2, second, {"batch": 2, "why": "second"}) is True
    assert store.plan() == first + second and [d["batch"] for d in store.batches()] == [1, 2]
    assert run_all(store) == [3, 4]
    assert store.read_trials()["batch"].tolist() == [1, 1, 1, 2, 2]


def test_faulted_attempts_are_counted_when_the_trial_is_handed_out_again(new_store):
    store = new_store(planned(2))
    for t in store.remaining_trials(store.plan(), set()):
        store.begin_trial(t.trial_index, 0.0)
        store.record_attempt(t.trial_index, 1, "fault", "injected", "2026-01-01T00:00:00.000+00:00", 0.5)
        store.record_attempt(t.trial_index, 2, "fault", "injected", "2026-01-01T00:00:00.000+00:00", 0.5)
        break  # stopped during the trial, its faults recorded, no final row
    store = new_store.reopen(store)
    ran = []
    for t in store.remaining_trials(store.plan(), store.done_indices()):
        if t.trial_index == 0:
            assert store.fault_attempts().get(0) == 2  # the retry count goes on
        store.begin_trial(t.trial_index, 0.0)
        store.record_trial(row(t), 1.0)
        ran.append(t.trial_index)
    assert ran == [0, 1]
    assert store.fault_attempts().get(1, 0) == 0


def test_state_status_and_heartbeat(new_store):
    store = new_store(planned(1))
    store.set_status("running", rig_time_s="3.500")
    state = store.state()
    assert state["status"] == "running" and float(state["rig_time_s"]) == 3.5
    before = state["updated_at"]
    time.sleep(0.02)
    store.heartbeat(7.25)
    after = store.state()
    assert after["updated_at"] > before and float(after["rig_time_s"]) == 7.25 and after["status"] == "running"
