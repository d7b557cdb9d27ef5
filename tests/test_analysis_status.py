import multiprocessing
import sqlite3
import time
from pathlib import Path

import pytest

from flexflip_cli.analysis.status import format_duration, format_status, read_status
from flexflip_cli.errors import InputError
from tests.helpers import Timing, interpreter_start
from tests.synthetic import live_writer, make_band_trials, write_run


def test_status_of_a_half_done_run(tmp_path: Path) -> None:
    df = make_band_trials(0, fault_fraction=0.1).head(400)
    write_run(tmp_path / "run", df, done=100, status="stopped", label="sweep A")
    st = read_status(tmp_path / "run")
    head = df.head(100)
    assert (st.planned, st.done, st.status, st.label) == (400, 100, "stopped", "sweep A")
    assert st.successes == int((head["outcome"] == "success").sum())
    assert st.faults == int((head["outcome"] == "fault").sum())
    assert st.current_trial == 100
    row = df.iloc[100]
    assert st.current_config == (row["x_mm"], row["z_mm"], row["theta_deg"])
    assert st.rig_time_s == pytest.approx(head["duration_s"].sum())
    assert st.eta_s == pytest.approx(head["duration_s"].sum() / 100 * 300)
    text = format_status(st)
    assert "100/400 trials (25.0 %)" in text and "status: stopped" in text
    assert f"x {row['x_mm']:g} mm" in text


def test_format_duration_is_the_format_of_plan_and_sweep() -> None:
    assert format_duration(12.4) == "0:00:12"
    assert format_duration(250) == "0:04:10"
    assert format_duration(7500) == "2:05:00"
    assert format_duration(15 * 86400 + 10 * 3600 + 36 * 60 + 41) == "15d 10:36:41"
    assert format_duration(None) == "unknown" and format_duration(float("nan")) == "unknown"


def test_plan_sweep_status_and_report_give_one_rig_time(tmp_path: Path) -> None:
    """plan's estimate is what the mock sweep takes, and every command writes it the same way."""
    import json
    import re

    from tests.helpers import PAPER_PROFILE, invoke

    grid = ["--x", "50:70:10", "--z", "120:130:2", "--theta", "0:12:3", "--repeats", "2"]
    for profile in (["--profile", PAPER_PROFILE, "--dry-run"], []):
        run = tmp_path / f"run{len(profile)}"
        plan = invoke("plan", *grid, *profile[:2])
        assert plan.exit_code == 0, plan.output
        planned = re.search(r"^rig time   ≈ (\S+) ", plan.stdout, re.M).group(1)
        estimate_s = json.loads(invoke("plan", *grid, *profile[:2], "--json").stdout)["estimated_rig_time_s"]
        r = invoke("sweep", *grid, *profile, "--out", run, "--no-progress")
        assert r.exit_code == 0, r.output
        swept = re.search(r"rig time (\S+), wall", r.stderr).group(1)
        state_s = float(dict(sqlite3.connect(run / "trials.sqlite").execute("SELECT key, value FROM state"))["rig_time_s"])
        assert state_s == pytest.approx(estimate_s, abs=1.0)  # the localizer's jitter moves the arm a little
        assert swept == planned
        status = invoke("status", run).stdout
        assert f"rig time  {swept}" in status and "ETA 0:00:00" in status


def test_not_a_run(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not a run directory"):
        read_status(tmp_path)


def test_status_follows_a_live_writer_without_disturbing_it(tmp_path: Path) -> None:
    n_trials = 150
    db = tmp_path / "trials.sqlite"
    ctx = multiprocessing.get_context("spawn")
    committed, committing = ctx.Value("i", 0), ctx.Value("i", 0)
    writer = ctx.Process(target=live_writer, args=(str(db), n_trials, committed, 0.004, committing))
    writer.start()
    try:
        deadline = time.monotonic() + 30
        while not db.exists() or committed.value == 0:
            assert time.monotonic() < deadline, "writer did not start"
            time.sleep(0.01)
        pace = interpreter_start()
        pace_before_s = pace()
        polls, last_done, slowest_s = 0, 0, 0.0
        while writer.is_alive() or polls == 0:
            before = committed.value
            t0 = time.monotonic()
            st = read_status(tmp_path)
            slowest_s = max(slowest_s, time.monotonic() - t0)
            after = committing.value
            assert before <= st.done <= after          # matches the journal at that instant
            assert st.done >= last_done                  # never goes backwards
            # One snapshot: the rig time in `state` agrees with the rows counted beside it.
            expected_rig_s = sum(20.0 + (i % 7) + (5.0 if i % 10 == 3 else 0.0)
                                 for i in range(st.done))
            assert st.rig_time_s == pytest.approx(expected_rig_s)
            assert st.faults == sum(1 for i in range(st.done) if i % 10 == 3)
            if st.done < n_trials:
                assert st.current_trial == st.done
            last_done = st.done
            polls += 1
        writer.join(30)
    finally:
        if writer.is_alive():
            writer.kill()
    assert writer.exitcode == 0                          # the writer never hit "database is locked"
    # No poll waited on the writer's lock: the slowest took no longer than the machine's pace
    # (a bare interpreter start, measured before and after) allows for one quick read.
    poll = Timing(slowest_s, max(pace_before_s, pace()))
    assert polls > 10 and poll.within(0.0), poll
    final = read_status(tmp_path)
    assert (final.done, final.planned, final.status) == (n_trials, n_trials, "finished")
    assert final.current_trial is None and final.eta_s == 0.0
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == n_trials
