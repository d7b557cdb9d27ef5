"""An adaptive sweep killed (-9) at random moments, or stopped by Ctrl-C, and resumed each time,
ends with exactly the plan, trials and design decisions of one that ran uninterrupted."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from helpers import ROOT

ARGS = ["--adaptive", "--x", "40:80:10", "--z", "116:135:1", "--theta", "0:12:1", "--batch", "20",
        "--max-trials", "200", "--seed", "4", "--no-progress"]
HANG_GUARD_S = 600


def start(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", *map(str, args)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def query(run, sql):
    if not (run / "trials.sqlite").exists():
        return []
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True, timeout=30)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def journal(run):
    """What must be identical: the plan, each trial's configuration, batch and outcome, the decisions."""
    plan = query(run, "SELECT trial_index, config_index, repeat, x_mm, z_mm, theta_deg, batch FROM plan ORDER BY trial_index")
    trials = query(run, "SELECT trial_index, config_index, repeat, x_mm, z_mm, theta_deg, batch, outcome, success"
                        " FROM trials ORDER BY trial_index")
    decisions = []
    for (text,) in query(run, "SELECT decision FROM batches ORDER BY batch"):
        d = json.loads(text)
        d.pop("choose_s")
        decisions.append(d)
    return plan, trials, decisions


@pytest.mark.slow
def test_kill_9_and_ctrl_c_then_resume_give_the_uninterrupted_run(tmp_path):
    ref = tmp_path / "ref"
    proc = start("--out", ref, *ARGS)
    assert proc.wait(timeout=HANG_GUARD_S) == 0
    ref_plan, ref_trials, ref_decisions = journal(ref)
    assert ref_decisions[-1]["stop"] and len(ref_decisions) >= 4
    assert [t[0] for t in ref_trials] == [p[0] for p in ref_plan]

    run = tmp_path / "run"
    proc = start("--out", run, *ARGS)
    # First Ctrl-C: the current trial finishes, the sweep stops (130) and is resumable.
    while proc.poll() is None and len(query(run, "SELECT 1 FROM trials")) < 30:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=HANG_GUARD_S) == 130
    rng = random.Random(11)
    kills, seen = 0, {}
    n_ref = len(ref_trials)
    while True:
        proc = start("--resume", run)
        done = len(query(run, "SELECT 1 FROM trials"))
        if done >= n_ref - 3 or kills >= 12:
            break  # the last resume runs to the end uninterrupted
        # Aim short of the end, so that the kill lands however fast the machine runs trials.
        target = min(done + rng.randint(3, 20), n_ref - 3)
        while proc.poll() is None and len(query(run, "SELECT 1 FROM trials")) < target:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.05))  # anywhere: mid-trial, mid-decision, mid-commit
        if proc.poll() is not None:
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        rows = {r[0]: r for r in query(run, "SELECT * FROM trials")}
        assert all(rows[i] == row for i, row in seen.items()), "a committed row changed"
        seen = rows
    assert proc.wait(timeout=HANG_GUARD_S) == 0
    assert kills >= 3
    plan, trials, decisions = journal(run)
    assert plan == ref_plan
    assert trials == ref_trials
    assert decisions == ref_decisions
    # Crashed attempts were recorded, and every one of them was run again.
    crashed = query(run, "SELECT DISTINCT trial_index FROM attempts WHERE outcome = 'aborted'")
    assert {c[0] for c in crashed} <= {t[0] for t in trials}
