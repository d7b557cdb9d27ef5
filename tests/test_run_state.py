"""A run says when it died: owner and heartbeat in the journal, `status` and `--watch` read them."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from datetime import datetime, timedelta, timezone

import psutil
import pytest
from helpers import MOCK_PROFILE, ROOT, flexflip

from flexflip_cli.cli_status import snapshot
from flexflip_cli.run_state import Owner, judge_liveness, owner_alive, process_start_time, stale_after_s, this_process

ARGS = ["--x", "30:90:10", "--z", "116:135:1", "--theta", "0:12:4", "--repeats", "2", "--no-progress"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def start_sweep(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "flexflip_cli", "sweep", *args], env=ENV,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def n_committed(run):
    if not (run / "trials.sqlite").exists():
        return 0
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True)
    try:
        return conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
    except sqlite3.OperationalError:
        return 0
    finally:
        conn.close()


def status_json(run):
    r = flexflip("status", run, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def wait_for(cond, what, timeout_s=60):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


# --- the liveness rules, against real processes ----------------------------------------------


def test_a_killed_owner_is_gone_and_a_live_one_is_not():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        wait_for(lambda: process_start_time(child.pid) is not None, "the child")
        owner = Owner(this_process().host, child.pid, process_start_time(child.pid))
        assert owner_alive(owner)
        state = {"status": "running", "updated_at": "2026-01-01T00:00:00+00:00", **owner.state_values()}
        live = judge_liveness(state)
        assert (live.state, live.process_gone) == ("running", False)
    finally:
        child.kill()
        child.wait()
    live = judge_liveness(state)
    assert (live.state, live.process_gone) == ("stopped", True)
    assert live.describe() == "stopped (process gone since 2026-01-01T00:00:00+00:00)"


def test_a_killed_owner_not_yet_reaped_is_gone():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        wait_for(lambda: process_start_time(child.pid) is not None, "the child")
        owner = Owner(this_process().host, child.pid, process_start_time(child.pid))
        state = {"status": "running", "updated_at": "2026-01-01T00:00:00+00:00", **owner.state_values()}
        os.kill(child.pid, signal.SIGKILL)  # and not reaped: a zombie until `wait`
        wait_for(lambda: psutil.Process(child.pid).status() == psutil.STATUS_ZOMBIE, "the zombie")
        live = judge_liveness(state)
        assert (live.state, live.process_gone) == ("stopped", True)
    finally:
        child.kill()
        child.wait()


def test_a_reused_pid_is_not_the_owner():
    me = this_process()
    assert owner_alive(me)
    impostor = Owner(me.host, me.pid, me.started - 3600.0)   # same pid, started an hour earlier
    assert not owner_alive(impostor)
    assert judge_liveness({"status": "running", **impostor.state_values()}).process_gone


def test_another_hosts_run_is_judged_by_its_heartbeat():
    now = datetime(2026, 5, 1, 12, 0, tzinfo=timezone.utc)
    owner = Owner("some-other-rig-pc", 4242, 1.0e9).state_values()
    fresh = (now - timedelta(seconds=60)).isoformat()
    stale = (now - timedelta(seconds=stale_after_s(14.0) + 1)).isoformat()
    assert not judge_liveness({"status": "running", "updated_at": fresh, **owner}, 14.0, now=now).process_gone
    assert judge_liveness({"status": "running", "updated_at": stale, **owner}, 14.0, now=now).process_gone
    # A pause writes no heartbeat: from another host it cannot be told dead.
    assert not judge_liveness({"status": "paused", "updated_at": stale, **owner}, 14.0, now=now).process_gone
    # Slow trials stretch the allowance: 20 trials of 60 s is 20 min.
    assert stale_after_s(60.0) == 1200.0
    # A final state is reported as it is, whoever owned it.
    final = judge_liveness({"status": "finished", "updated_at": stale, **owner}, 14.0, now=now)
    assert (final.state, final.process_gone, final.final) == ("finished", False, True)


def test_a_run_without_an_owner_reads_as_its_journal_says():
    live = judge_liveness({"status": "running", "updated_at": "x"})
    assert (live.state, live.process_gone, live.owner) == ("running", False, None)


# --- end to end: a real sweep process -------------------------------------------------------


@pytest.mark.slow
def test_kill_9_reads_as_stopped_and_watch_ends(tmp_path):
    run = tmp_path / "run"
    proc = start_sweep("--out", run, "--no-progress")          # the paper's 9100 trials
    try:
        wait_for(lambda: n_committed(run) > 0, "the first committed trial")
        _, live, _ = snapshot(run)
        assert live.state == "running" and live.owner.pid == proc.pid
        assert live.process_gone is False and live.heartbeat_at
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    st = status_json(run)
    assert st["state"] == "stopped" and st["process_gone"] is True and st["journal_status"] == "running"
    assert st["gone_since"] == st["heartbeat_at"]
    text = flexflip("status", run)
    assert f"status: stopped (process gone since {st['heartbeat_at']})" in text.stdout
    watch = flexflip("status", run, "--watch", "--interval-s", "0.05", timeout=120)
    assert watch.returncode == 0 and watch.stdout.count("progress ") == 1
    # Resumed, it is running again under its new owner, then finished.
    assert start_sweep("--resume", run).wait(timeout=120) == 0
    st = status_json(run)
    assert (st["state"], st["process_gone"], st["done"]) == ("finished", False, st["planned"])
    assert st["adaptive"] is None and "design " not in flexflip("status", run).stdout  # a grid sweep


@pytest.mark.slow
def test_exit_3_from_a_device_fault_leaves_an_aborted_run(tmp_path):
    profile = tmp_path / "faulty.toml"
    profile.write_text(MOCK_PROFILE.read_text().replace("protective_stop = 0.0", "protective_stop = 0.02"))
    run = tmp_path / "run"
    r = flexflip("sweep", "--profile", profile, "--out", run, *ARGS)
    assert r.returncode == 3, r.stderr
    st = status_json(run)
    assert st["state"] == "aborted" and not st["process_gone"]
    assert "protective stop" in st["reason"].lower()
    watch = flexflip("status", run, "--watch", "--interval-s", "0.05", timeout=120)
    assert watch.returncode == 0 and "status: aborted (" in watch.stdout


@pytest.mark.slow
def test_watch_waits_through_created_then_ends_on_finished(tmp_path):
    run = tmp_path / "run"
    script = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from flexflip_cli import sweeps
        from flexflip_cli.grid import AxisRange, GridSpec
        prof = sweeps.prepare_profile(None, False)
        spec = GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), 2)
        store = sweeps.create_run(Path({str(run)!r}), prof, spec, "random", 0)
        print("created", flush=True)
        sys.stdin.readline()
        sweeps.run_stored(store, prof)
    """)
    with subprocess.Popen([sys.executable, "-c", script], env=ENV, stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True) as owner:
        assert owner.stdout.readline().strip() == "created"
        assert status_json(run)["state"] == "created"
        with subprocess.Popen(
            [sys.executable, "-m", "flexflip_cli", "status", str(run), "--watch", "--interval-s", "0.05"],
            env=ENV, stdout=subprocess.PIPE, text=True,
        ) as watch:  # fmt: skip
            seen = []
            while len(seen) < 3:                  # three refreshes while the run is still `created`
                line = watch.stdout.readline()
                assert line, "status --watch ended while the run was only created"
                if line.startswith("run "):
                    seen.append(line)
            assert all("status: created" in line for line in seen)
            owner.stdin.write("go\n")
            owner.stdin.flush()
            assert owner.wait(timeout=120) == 0
            rest, _ = watch.communicate(timeout=120)
            assert watch.returncode == 0
        last = [ln for ln in rest.splitlines() if ln.startswith("run ")][-1]
        assert "status: finished" in last


# --- flexflip runs: a folder's runs and their states ------------------------------------------


def test_runs_lists_each_run_with_its_state_kind_and_source(tmp_path):
    from helpers import PAPER_PROFILE, invoke

    folder = tmp_path / "runs"
    grid = ["--x", "60:60:10", "--z", "126:127:1", "--theta", "5:6:1", "--repeats", "1", "--no-progress"]
    assert invoke("sweep", *grid, "--out", folder / "a").exit_code == 0
    assert invoke("trials", "--at", "60,127,6.2", "--repeats", "3", "--label", "Printing paper (80 gsm)", "--profile",
                  PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics", "--out", folder / "v80",
                  "--no-progress").exit_code == 0
    assert invoke("sweep", *grid, "--out", folder / "dead").exit_code == 0
    # A sweep whose process died (kill -9): the journal still says running; its owner is gone.
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    gone = Owner(this_process().host, child.pid, time.time() - 5.0)
    conn = sqlite3.connect(folder / "dead" / "trials.sqlite")
    with conn:
        for key, value in {"status": "running", "updated_at": "2026-01-01T00:00:00+00:00", **gone.state_values()}.items():
            conn.execute("INSERT OR REPLACE INTO state (key, value) VALUES (?, ?)", (key, str(value)))
    conn.close()
    (folder / "broken").mkdir()
    (folder / "broken" / "trials.sqlite").write_text("not a journal")
    (folder / "notes").mkdir()  # not a run: not listed

    r = invoke("runs", folder, "--json")
    assert r.exit_code == 0, r.output
    rows = {row["name"]: row for row in json.loads(r.stdout)}
    assert list(rows) == ["a", "broken", "dead", "v80"]
    assert (rows["a"]["state"], rows["a"]["done"], rows["a"]["planned"], rows["a"]["kind"]) == ("finished", 4, 4, "grid")
    assert rows["a"]["source"] == "mock surrogate"
    assert (rows["v80"]["kind"], rows["v80"]["source"], rows["v80"]["label"]) == ("trials", "mechanics dry run",
                                                                                  "Printing paper (80 gsm)")
    assert rows["dead"]["state"] == "stopped" and "process gone" in rows["dead"]["state_text"]
    assert rows["broken"]["state"] == "unreadable" and "broken" in r.stderr
    text = invoke("runs", folder)
    lines = text.stdout.splitlines()
    assert lines[0].split() == ["run", "state", "trials", "kind", "source", "heartbeat", "(UTC)", "label"]
    a = next(line for line in lines if line.startswith("a "))
    assert a.split()[:4] == ["a", "finished", "4/4", "grid"]
    r = invoke("runs", tmp_path / "nowhere")
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and "is not a directory" in r.stderr


# --- flexflip stop: a running sweep finishes its trial and stops --------------------------------


def test_stop_makes_a_running_sweep_finish_its_trial_and_stop(tmp_path):
    from helpers import invoke

    run = tmp_path / "run"
    grid = ["--x", "30:90:2", "--z", "116:135:1", "--theta", "0:12:1", "--repeats", "5", "--no-progress"]  # 40 300 trials
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", *grid, "--out", str(run)], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: n_committed(run) >= 20, "the first trials", timeout_s=120)
        r = invoke("stop", run)
    finally:
        _, err = proc.communicate(timeout=300)
    assert r.exit_code == 0, r.output
    assert proc.returncode == 130, err  # a first Ctrl-C's stop: resumable
    assert "finishing the current trial, then stopping" in err
    assert r.stdout.startswith(f"{run}: stopped")
    doc = status_json(run)
    assert doc["state"] == "stopped" and 20 <= doc["done"] < 40_300
    assert n_committed(run) == doc["done"]
    # Nothing left to stop: exit 2, one line.
    again = invoke("stop", run)
    assert again.exit_code == 2 and again.stderr.count("\n") == 1 and "no sweep to stop" in again.stderr


def test_stop_refuses_a_finished_run_a_dead_sweep_and_a_missing_run(tmp_path):
    from helpers import invoke

    run = tmp_path / "done"
    assert invoke("sweep", "--x", "60:60:10", "--z", "126:127:1", "--theta", "6:6:1", "--repeats", "1",
                  "--out", run, "--no-progress").exit_code == 0
    for target, message in ((run, "is finished: no sweep to stop"), (tmp_path / "none", "not a run directory")):
        r = invoke("stop", target)
        assert r.exit_code == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    gone = Owner(this_process().host, child.pid, time.time() - 5.0)
    conn = sqlite3.connect(run / "trials.sqlite")
    with conn:
        for key, value in {"status": "running", **gone.state_values()}.items():
            conn.execute("INSERT OR REPLACE INTO state (key, value) VALUES (?, ?)", (key, str(value)))
    conn.close()
    r = invoke("stop", run)
    assert r.exit_code == 2 and "process gone" in r.stderr
