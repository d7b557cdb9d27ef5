"""Claim + commit overhead per trial: the shared store (PostgreSQL) with 1, 2 and 4 workers,
against the SQLite journal of one rig. No rig: each loop step is what the store costs a trial.

SQLite: `begin_trial` + `record_trial` on a run directory (synchronous=NORMAL, the mock default).
PostgreSQL: claim (`FOR UPDATE SKIP LOCKED`), `begin_trial` (lease renewal), `record_trial`
(row + release in one transaction), in W worker processes at once, each with its heartbeat.
The server is the tests' throwaway one on loopback (fsync off, as a test cluster); a lab server
that flushes every commit to disk adds its disk's flush time to each commit.

Run: pytest tests/benchmarks/bench_shared.py -s
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid

import pytest

psycopg = pytest.importorskip("psycopg")

from flexflip_cli import sweeps  # noqa: E402
from flexflip_cli.grid import GridSpec  # noqa: E402
from flexflip_cli.profile import load_profile  # noqa: E402
from flexflip_cli.shared_store import SharedRun, create_shared_run  # noqa: E402
from flexflip_cli.store import TrialRow  # noqa: E402
from tests.helpers import ROOT  # noqa: E402

N_TRIALS = 2000
WORKER_CODE = r"""
import json, sys, time
from flexflip_cli.profile import load_profile
from flexflip_cli.shared_store import SharedRun, SharedRunStore
from flexflip_cli.store import RigIdentity, TrialRow
url, run = sys.argv[1], sys.argv[2]
prof = load_profile()
store = SharedRunStore(SharedRun(url, run), RigIdentity.of(prof.data), 30.0)
store.register()
n, t0 = 0, time.time()
for t in store.remaining_trials([], set()):
    store.begin_trial(t.trial_index, 0.0)
    store.record_trial(TrialRow(t, "success", None, None, "2026-01-01T00:00:00.000+00:00", 1.0, 0.0, 1), 0.0)
    n += 1
t1 = time.time()
store.close()
print(json.dumps({"n": n, "start": t0, "end": t1}))
"""


def _row(t) -> TrialRow:
    return TrialRow(t, "success", None, None, "2026-01-01T00:00:00.000+00:00", 1.0, 0.0, 1)


def sqlite_per_trial_s(tmp_path, grid: GridSpec) -> float:
    prof = load_profile()
    store = sweeps.create_run(tmp_path / "sqlite-run", prof, grid, "random", 0)
    plan = store.plan()[:N_TRIALS]
    t0 = time.perf_counter()
    for t in store.remaining_trials(plan, store.done_indices()):
        store.begin_trial(t.trial_index, 0.0)
        store.record_trial(_row(t), 0.0)
    dt = time.perf_counter() - t0
    store.close()
    return dt / len(plan)


def shared_per_trial_s(url: str, grid: GridSpec, workers: int) -> tuple[float, float]:
    """(wall per committed trial over all workers, mean latency per trial within one worker)."""
    ref = SharedRun(url, f"bench-{uuid.uuid4().hex[:8]}")
    trials, manifest = sweeps.plan_run(load_profile(), grid, "random", 0)
    create_shared_run(ref, manifest, trials[:N_TRIALS])
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    procs = [subprocess.Popen([sys.executable, "-c", WORKER_CODE, url, ref.name], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(workers)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
        results.append(json.loads(out.strip().splitlines()[-1]))
    n = sum(r["n"] for r in results)
    assert n == N_TRIALS
    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT COUNT(*), COUNT(DISTINCT trial_index) FROM flexflip_trials WHERE run = %s",
                            (ref.name,)).fetchone()
    assert rows == (N_TRIALS, N_TRIALS)
    wall = max(r["end"] for r in results) - min(r["start"] for r in results)
    latency = sum((r["end"] - r["start"]) / r["n"] for r in results if r["n"]) / len(results)
    return wall / n, latency


@pytest.mark.benchmark
def test_claim_and_commit_overhead_per_trial(pg_server, tmp_path):
    grid = GridSpec.paper()
    base = sqlite_per_trial_s(tmp_path, grid)
    print(f"\n{N_TRIALS} trials, no rig: store cost per trial")
    print(f"SQLite journal, 1 rig:        {1e3 * base:7.2f} ms/trial")
    for workers in (1, 2, 4):
        per, latency = shared_per_trial_s(pg_server.url, grid, workers)
        print(f"PostgreSQL, {workers} worker(s):     {1e3 * per:7.2f} ms/trial of the run "
              f"({per / base:4.1f}x SQLite), {1e3 * latency:6.2f} ms per trial in each worker")
    print("a real trial takes ~20 s of rig time (the mock's estimate): either store costs < 0.1 % of it")
