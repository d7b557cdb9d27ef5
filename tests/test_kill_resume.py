"""kill -9 at random moments, then --resume, many times: nothing lost, nothing run twice."""

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

from helpers import ROOT

ARGS = ["--x", "30:90:10", "--z", "116:135:1", "--theta", "0:12:4", "--repeats", "2", "--no-progress"]


def start(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "flexflip_cli", "sweep", *args], env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def committed(run):
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True)
    try:
        return {r[0]: r for r in conn.execute("SELECT * FROM trials")}
    finally:
        conn.close()


def test_kill_9_and_resume_loses_nothing(tmp_path):
    run = tmp_path / "run"
    rng = random.Random(7)
    proc = start("--out", str(run), "--seed", "5", *ARGS)
    seen: dict = {}
    kills = 0
    for _ in range(40):
        try:
            proc.wait(timeout=rng.uniform(0.3, 1.2))
            break
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            kills += 1
        if run.exists() and (run / "trials.sqlite").exists():
            rows = committed(run)
            assert all(rows[i] == row for i, row in seen.items()), "a committed row changed"
            seen = rows
        proc = start("--resume", str(run)) if (run / "manifest.json").exists() else start("--out", str(run), "--seed", "5", *ARGS)
    else:
        proc.wait(timeout=60)
    assert proc.returncode == 0
    assert kills >= 3
    conn = sqlite3.connect(run / "trials.sqlite")
    plan = conn.execute("SELECT trial_index, x_mm, z_mm, theta_deg FROM plan ORDER BY trial_index").fetchall()
    done = conn.execute("SELECT trial_index, x_mm, z_mm, theta_deg FROM trials ORDER BY trial_index").fetchall()
    assert done == plan and len(plan) == 7 * 20 * 4 * 2
    rows = committed(run)
    assert all(rows[i] == row for i, row in seen.items())


def test_first_ctrl_c_finishes_the_trial_and_resumes(tmp_path):
    run = tmp_path / "run"
    proc = start("--out", str(run), *ARGS)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not ((run / "trials.sqlite").exists() and committed(run)):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    n = len(committed(run))
    assert 0 < n < 7 * 20 * 4 * 2
    proc = start("--resume", str(run))
    assert proc.wait(timeout=60) == 0
    assert len(committed(run)) == 7 * 20 * 4 * 2
