"""Sweep speed on the mock rig, each figure against a baseline measured in the same run.

1. The in-process sweep loop (`run_stored` of the paper's 9100-trial grid) against a bare loop
   that commits one full trial row per transaction into the real journal schema, with the
   sync setting the mock run uses: goal ≤ 5×.
2. The whole default sweep as a user runs it (`flexflip sweep --out DIR`, a fresh interpreter:
   imports, planning, the run directory, 9100 trials): goal ≤ 2 s on the 2-core machine; printed
   also against a fresh interpreter that only imports numpy.

Run: pytest tests/benchmarks/bench_sweep.py -s
"""

from __future__ import annotations

import os
import sqlite3
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flexflip_cli import store as store_module
from flexflip_cli import sweeps
from flexflip_cli.grid import GridSpec
from flexflip_cli.profile import load_profile

ROOT = Path(__file__).resolve().parents[2]
REPEATS = 3


def bare_commits(path: Path, rows: list[tuple], sync: str) -> tuple[float, float]:
    """The floor: the journal's own schema, one INSERT of a whole trial row + COMMIT per trial.
    (wall s, CPU s)."""
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(f"PRAGMA synchronous={sync}")
    conn.executescript(store_module._SCHEMA)
    insert = f"INSERT INTO trials VALUES ({', '.join('?' * len(rows[0]))})"
    t0, c0 = time.perf_counter(), time.process_time()
    for row in rows:
        conn.execute("BEGIN IMMEDIATE")
        conn.execute(insert, row)
        conn.execute("COMMIT")
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    conn.close()
    return dt, dc


def fresh_interpreter(*args: str, cwd: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, cwd=cwd, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


@pytest.mark.benchmark
def test_full_mock_sweep_throughput(tmp_path):
    prof = load_profile()
    grid = GridSpec.paper()
    loops, bares, plans, loop_cpu, bare_cpu = [], [], [], [], []
    for k in range(REPEATS):
        t0 = time.perf_counter()
        store = sweeps.create_run(tmp_path / f"run{k}", prof, grid, "random", 0)
        plans.append(time.perf_counter() - t0)
        t1, c1 = time.perf_counter(), time.process_time()
        result = sweeps.run_stored(store, prof)
        loops.append(time.perf_counter() - t1)
        loop_cpu.append(time.process_time() - c1)
        assert result.done == grid.n_trials
        conn = sqlite3.connect(tmp_path / f"run{k}" / "trials.sqlite")
        rows = conn.execute("SELECT * FROM trials ORDER BY trial_index").fetchall()
        conn.close()
        wall, cpu = bare_commits(tmp_path / f"bare{k}.sqlite", rows, sweeps.journal_sync(prof).upper())
        bares.append(wall)
        bare_cpu.append(cpu)
    ratios = [a / b for a, b in zip(loops, bares)]
    n = grid.n_trials
    loop, bare = statistics.median(loops), statistics.median(bares)
    print(f"\nin-process sweep loop: {n} trials in {loop:.2f} s ({n / loop:,.0f} trials/s); "
          f"plan + run directory {statistics.median(plans):.2f} s")
    print(f"bare one-commit-per-trial loop, real schema: {bare:.2f} s ({n / bare:,.0f} commits/s)")
    print(f"ratio loop/bare: {statistics.median(ratios):.1f}x (runs: {', '.join(f'{r:.1f}' for r in ratios)}; goal <= 5)")
    cpu_ratios = [a / b for a, b in zip(loop_cpu, bare_cpu)]
    print(f"  in CPU time (steadier on a shared machine): {statistics.median(loop_cpu) / n * 1e6:.0f} us/trial "
          f"against {statistics.median(bare_cpu) / n * 1e6:.0f} us/commit, {statistics.median(cpu_ratios):.1f}x")

    walls, numpys = [], []
    for k in range(REPEATS):
        numpys.append(fresh_interpreter("-c", "import numpy", cwd=tmp_path))
        walls.append(fresh_interpreter("-m", "flexflip_cli", "sweep", "--out", f"cli{k}", "--no-progress", cwd=tmp_path))
    wall, numpy_s = statistics.median(walls), statistics.median(numpys)
    print(f"whole default sweep (flexflip sweep --out DIR, {n} trials): {wall:.2f} s "
          f"(runs: {', '.join(f'{w:.2f}' for w in walls)}; goal <= 2 s)")
    print(f"  = {wall / numpy_s:.1f}x a fresh `python -c 'import numpy'` ({numpy_s:.2f} s)")
