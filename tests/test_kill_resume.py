"""kill -9 at random moments, then --resume, many times: nothing lost, nothing run twice."""

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from helpers import ROOT

ARGS = ["--x", "30:90:10", "--z", "116:135:1", "--theta", "0:12:4", "--repeats", "2", "--no-progress"]


def start(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "flexflip_cli", "sweep", *args], env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


TOTAL = 7 * 20 * 4 * 2
# Generous waits for a process that must end by itself: they only keep a hang from blocking CI.
HANG_GUARD_S = 300


def committed(run):
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True)
    try:
        return {r[0]: r for r in conn.execute("SELECT * FROM trials")}
    finally:
        conn.close()


def n_committed(run) -> int:
    """Trials committed so far; 0 while the run does not exist yet (it appears whole, by rename)."""
    if not (run / "trials.sqlite").exists():
        return 0
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True, timeout=30)
    try:
        return conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
    finally:
        conn.close()


def kill_once_committed(proc, run, at_least: int, jitter_s: float) -> bool:
    """kill -9 `proc` once `at_least` trials are committed (plus a random moment, so the kill
    lands anywhere in a trial); False if the sweep ended by itself first."""
    while proc.poll() is None:
        if n_committed(run) >= at_least:
            time.sleep(jitter_s)
            if proc.poll() is not None:
                return False
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.002)
    return False


@pytest.mark.slow
def test_kill_9_and_resume_loses_nothing(tmp_path):
    run = tmp_path / "run"
    rng = random.Random(7)
    proc = start("--out", str(run), "--seed", "5", *ARGS)
    seen: dict = {}
    landed = []
    for _ in range(6):
        before = len(seen)
        if not kill_once_committed(proc, run, before + rng.randint(1, 60), rng.uniform(0, 0.005)):
            break
        rows = committed(run)
        # The kill landed mid-sweep: this process had committed trials of its own, not all.
        assert before < len(rows) < TOTAL, (before, len(rows))
        assert all(rows[i] == row for i, row in seen.items()), "a committed row changed"
        landed.append(len(rows))
        seen = rows
        proc = start("--resume", str(run))
    proc.wait(timeout=HANG_GUARD_S)
    assert proc.returncode == 0
    assert len(landed) >= 3, landed
    conn = sqlite3.connect(run / "trials.sqlite")
    plan = conn.execute("SELECT trial_index, x_mm, z_mm, theta_deg FROM plan ORDER BY trial_index").fetchall()
    done = conn.execute("SELECT trial_index, x_mm, z_mm, theta_deg FROM trials ORDER BY trial_index").fetchall()
    assert done == plan and len(plan) == TOTAL
    rows = committed(run)
    assert all(rows[i] == row for i, row in seen.items())


@pytest.mark.slow
def test_first_ctrl_c_finishes_the_trial_and_resumes(tmp_path):
    run = tmp_path / "run"
    proc = start("--out", str(run), *ARGS)
    while proc.poll() is None and n_committed(run) == 0:
        time.sleep(0.002)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=HANG_GUARD_S) == 130
    n = len(committed(run))
    assert 0 < n < TOTAL
    proc = start("--resume", str(run))
    assert proc.wait(timeout=HANG_GUARD_S) == 0
    assert len(committed(run)) == TOTAL
