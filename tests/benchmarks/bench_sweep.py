"""Sweep throughput on the mock rig against a bare loop of per-trial SQLite commits.

Run: pytest tests/benchmarks/bench_sweep.py -s
"""

import sqlite3
import time

import pytest

from flexflip_cli import sweeps
from flexflip_cli.grid import GridSpec
from flexflip_cli.profile import load_profile


def bare_commits(path, n: int) -> float:
    """The floor: one INSERT + COMMIT per trial, same journal mode and sync, nothing else."""
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    conn.execute("CREATE TABLE t (i INTEGER PRIMARY KEY, x REAL, z REAL, th REAL, outcome TEXT)")
    t0 = time.perf_counter()
    for i in range(n):
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("INSERT INTO t VALUES (?, ?, ?, ?, ?)", (i, 60.0, 127.0, 6.0, "success"))
        conn.execute("COMMIT")
    dt = time.perf_counter() - t0
    conn.close()
    return dt


@pytest.mark.benchmark
def test_full_mock_sweep_throughput(tmp_path):
    prof = load_profile()
    grid = GridSpec.paper()
    t0 = time.perf_counter()
    store = sweeps.create_run(tmp_path / "run", prof, grid, "random", 0)
    t_plan = time.perf_counter() - t0
    t1 = time.perf_counter()
    result = sweeps.run_stored(store, prof)
    t_run = time.perf_counter() - t1
    t_bare = bare_commits(tmp_path / "bare.sqlite", grid.n_trials)
    n = result.done
    print(f"\nfull mock sweep: {n} trials, plan+create {t_plan:.2f} s, run {t_run:.2f} s -> {n / t_run:,.0f} trials/s")
    print(f"bare per-trial SQLite commit loop: {t_bare:.2f} s -> {n / t_bare:,.0f} commits/s")
    print(f"ratio sweep/bare: {t_run / t_bare:.1f}x   (rig time simulated: {result.rig_time_s / 3600:.1f} h)")
    assert n == grid.n_trials
