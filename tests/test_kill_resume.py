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


# A sweep that kills itself (SIGKILL, nothing runs after it) in the middle of one trial: after
# the moves and both pressures, while the judge decides.
CRASH_MID_TRIAL = """
import os, signal, sys
from pathlib import Path
from flexflip_cli import sweeps
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.profile import load_profile

run, die_at = Path(sys.argv[1]), int(sys.argv[2])
prof = load_profile()
grid = GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), 2)
store = sweeps.create_run(run, prof, grid, "random", 3) if not run.exists() else sweeps.open_run(run)[0]
rig = sweeps.build_rig(prof, 3)
judge = rig.judge.judge

def judge_or_die(ctx):
    if ctx.trial_index == die_at:
        os.kill(os.getpid(), signal.SIGKILL)
    return judge(ctx)

rig.judge.judge = judge_or_die
sweeps.run_stored(store, prof, rig=rig)
"""


def crash_mid_trial(run, die_at: int) -> int:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", CRASH_MID_TRIAL, str(run), str(die_at)], env=env,
                          timeout=HANG_GUARD_S).returncode


def test_a_trial_in_progress_at_a_crash_is_recorded_and_run_again(tmp_path):
    from flexflip_cli.store import read_attempts, read_trials
    from helpers import invoke

    reference = tmp_path / "reference"
    assert crash_mid_trial(reference, -1) == 0  # dies nowhere: the uninterrupted run
    run = tmp_path / "run"
    for die_at in (0, 5, 6, 17):  # the first trial, later ones, two in a row
        assert crash_mid_trial(run, die_at) == -signal.SIGKILL
        assert sorted(committed(run)) == list(range(die_at))  # the trials before it, not it
    assert invoke("sweep", "--resume", run, "--no-progress").exit_code == 0
    attempts = read_attempts(run)
    crashed = attempts[attempts.outcome == "aborted"]
    assert sorted(crashed.trial_index) == [0, 5, 6, 17]
    assert set(crashed.reason) == {"the sweep process ended during this trial"}
    # Each was run again once, and decided as the uninterrupted run decided it.
    ours, theirs = read_trials(run), read_trials(reference)
    assert list(ours.trial_index) == list(theirs.trial_index) == list(range(len(theirs)))
    keys = ["trial_index", "x_mm", "z_mm", "theta_deg", "outcome", "failure_mode", "attempt"]
    assert ours[keys].equals(theirs[keys])
