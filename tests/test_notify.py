"""Telling someone: a notify command gets pause, alarm, stop, abort and finish as JSON on stdin."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest
from helpers import MOCK_PROFILE, ROOT, flexflip, interpreter_start, timed

from flexflip_cli import sweeps
from flexflip_cli.events import read_events
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.profile import load_profile

GRID = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:6", "--repeats", "1"]  # 36 trials


@pytest.fixture
def recorder(tmp_path):
    """A real script that appends the event it reads on stdin to a file, and its command line."""
    script = tmp_path / "notify.py"
    script.write_text(textwrap.dedent("""
        import json, os, sys
        event = json.loads(sys.stdin.read())
        with open(sys.argv[1], "a") as f:
            f.write(json.dumps({**event, "notify_pid": os.getpid()}) + "\\n")
    """))
    received = tmp_path / "received.jsonl"

    def read():
        return [json.loads(line) for line in received.read_text().splitlines()] if received.exists() else []

    return f"{sys.executable} {script} {received}", read


def profile_with(tmp_path, runner_lines="", replace=()):
    text = MOCK_PROFILE.read_text()
    for old, new in replace:
        text = text.replace(old, new)
    text = text.replace('on_consecutive_faults = "abort"\n', 'on_consecutive_faults = "abort"\n' + runner_lines)
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


def test_notify_gets_the_finish_event(tmp_path, recorder):
    command, received = recorder
    run = tmp_path / "run"
    r = flexflip("sweep", "--out", run, "--no-progress", "--notify", command, *GRID)
    assert r.returncode == 0, r.stderr
    (event,) = received()
    assert event["event"] == "finish" and event["run"] == str(run)
    assert event["done"] == event["total"] == 36 and event["time"] and "counts" in event
    assert "notify_failed" not in [e["event"] for e in read_events(run)]


def test_the_profile_command_gets_an_abort_with_its_reason(tmp_path, recorder):
    command, received = recorder
    profile = profile_with(tmp_path, f"on_event = {json.dumps(command)}\n",
                           [("protective_stop = 0.0", "protective_stop = 0.05")])  # fmt: skip
    r = flexflip("sweep", "--profile", profile, "--out", tmp_path / "run", "--no-progress", *GRID)
    assert r.returncode == 3, r.stderr
    (event,) = received()
    assert event["event"] == "abort" and "protective stop" in event["reason"].lower()


@pytest.mark.slow
def test_notify_gets_the_sentinel_alarm_then_the_stop(tmp_path, recorder):
    command, received = recorder
    profile = profile_with(tmp_path, replace=[("# drift_after_trials = 2000", "drift_after_trials = 20"),
                                              ("# drift_peak_success = 0.6", "drift_peak_success = 0.2"),
                                              ("# drift_over_trials = 1000", "drift_over_trials = 0")])  # fmt: skip
    r = flexflip("sweep", "--profile", profile, "--out", tmp_path / "run", "--no-progress", "--notify", command,
                 "--x", "50:70:10", "--z", "116:135:1", "--theta", "0:12:3", "--repeats", "1",
                 "--sentinel", "60,127,6.2", "--sentinel-every", "2", "--sentinel-baseline", "0.96")  # fmt: skip
    assert r.returncode == 3, r.stderr
    events = received()
    assert [e["event"] for e in events] == ["alarm", "stop"]
    assert events[0]["reason"].startswith("sentinel alarm at trial") and events[0]["sentinel"]["alarms"] == 1


def test_pauses_are_notified(tmp_path, recorder):
    command, received = recorder
    profile = profile_with(tmp_path, replace=[("tag_lost = 0.0", "tag_lost = 1.0"),
                                              ('on_consecutive_faults = "abort"', 'on_consecutive_faults = "pause"')])  # fmt: skip
    prof = load_profile(profile)
    store = sweeps.create_run(tmp_path / "run", prof, GridSpec(AxisRange(60, 60, 1), AxisRange(127, 127, 1),
                                                                AxisRange(0, 12, 6), 2), "random", 0)  # fmt: skip
    asked = []
    result = sweeps.run_stored(store, prof, on_pause=lambda why: asked.append(why) or True, notify=command)
    assert result.status == "finished" and result.counts == {"fault": 6}
    kinds = [e["event"] for e in received()]
    assert kinds == ["pause"] * len(asked) + ["finish"] and len(asked) >= 1
    assert all("consecutive faults" in e["reason"] for e in received()[:-1])


def test_a_failing_command_is_logged_and_never_fatal(tmp_path):
    run = tmp_path / "run"
    command = f"{sys.executable} -c \"import sys; sys.stdin.read(); print('mail server down', file=sys.stderr); sys.exit(4)\""
    r = flexflip("sweep", "--out", run, "--no-progress", "--notify", command, *GRID)
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("flexflip: warning: notify")]
    assert len(warnings) == 1 and "exited with 4: mail server down" in warnings[0]
    failed = [e for e in read_events(run) if e["event"] == "notify_failed"]
    assert len(failed) == 1 and failed[0]["for_event"] == "finish" and "exited with 4" in failed[0]["reason"]
    r = flexflip("sweep", "--out", tmp_path / "run2", "--no-progress", "--notify", "/nonexistent/notify-me", *GRID)
    assert r.returncode == 0 and "exited with 127" in r.stderr   # the shell could not find it


def test_a_hanging_command_is_killed_at_its_timeout(tmp_path):
    pid_file = tmp_path / "pid"
    hang = tmp_path / "hang.py"
    hang.write_text(f"import os, time\nopen({str(pid_file)!r}, 'w').write(str(os.getpid()))\ntime.sleep(3600)\n")
    profile = profile_with(tmp_path, f"on_event = {json.dumps(f'{sys.executable} {hang}')}\non_event_timeout_s = 1.0\n")
    run = tmp_path / "run"
    r = flexflip("sweep", "--profile", profile, "--out", run, "--no-progress", *GRID)
    assert r.returncode == 0, r.stderr
    assert "did not finish within 1 s (killed, with its process group)" in r.stderr
    (failed,) = [e for e in read_events(run) if e["event"] == "notify_failed"]
    assert failed["for_event"] == "finish"
    pid = int(pid_file.read_text())
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


@pytest.mark.parametrize("line, message", [
    ("on_event = 5\n", "runner.on_event: must be a string"),
    ("on_event_timeout_s = 0\n", "runner.on_event_timeout_s: must be > 0"),
    ("on_event_timeout = 3\n", "runner.on_event_timeout: unknown key"),
])  # fmt: skip
def test_the_notify_settings_are_validated(tmp_path, line, message):
    profile = profile_with(tmp_path, line)
    r = flexflip("sweep", "--profile", profile, "--out", tmp_path / "run", *GRID)
    assert r.returncode == 2 and message in r.stderr and not (tmp_path / "run").exists()


def test_notify_on_resume(tmp_path, recorder):
    command, received = recorder
    run = tmp_path / "run"
    prof = load_profile()
    store = sweeps.create_run(run, prof, GridSpec(AxisRange(60, 60, 1), AxisRange(127, 127, 1), AxisRange(6, 6, 1), 3),
                              "random", 0)  # fmt: skip
    store.close()
    r = flexflip("sweep", "--resume", run, "--no-progress", "--notify", command)
    assert r.returncode == 0, r.stderr
    assert [e["event"] for e in received()] == ["finish"]
    assert os.path.exists(run / "events.jsonl")


def notifier_in_a_child(command: str, timeout_s: float) -> dict:
    """Run one notification in a fresh interpreter: what it reported and the child's peak memory."""
    code = textwrap.dedent(f"""
        import json, resource, sys
        from flexflip_cli.events import Event, Notifier
        failed = []
        Notifier({command!r}, timeout_s={timeout_s}, on_failure=failed.append)(Event("finish", "now"))
        print(json.dumps({{"failed": [e.to_json() for e in failed],
                          "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    return {**json.loads(r.stdout), "stderr": r.stderr}


@pytest.mark.parametrize("then, timeout_s, reason", [
    ("exit 1", 60.0, "exited with 1: smtp: refused"),
    ("sleep 60", 10.0, "did not finish within 10 s (killed, with its process group): smtp: refused"),
])  # fmt: skip
def test_a_flood_on_stderr_is_kept_bounded_and_still_reported(then, timeout_s, reason):
    quiet = notifier_in_a_child("exit 0", timeout_s)
    # 100 MB on stderr, then a last line: only the tail is kept, and the reason quotes it.
    flood = notifier_in_a_child(f"{{ head -c 100000000 /dev/zero; echo; echo 'smtp: refused'; }} >&2; {then}", timeout_s)
    assert flood["peak_kib"] - quiet["peak_kib"] < 32 * 1024, (flood["peak_kib"], quiet["peak_kib"])
    (failed,) = flood["failed"]
    assert failed["event"] == "notify_failed" and failed["for_event"] == "finish"
    assert failed["reason"].endswith(reason) and failed["reason"] in flood["stderr"], failed


def test_a_child_that_leaves_the_group_holding_stderr_does_not_hold_the_sweep(tmp_path):
    pid_file = tmp_path / "pid"
    # The shell succeeds at once; what it detached (a new session) keeps stderr open for a minute.
    command = f"setsid sh -c 'echo $$ > {pid_file}; exec sleep 60' & exit 0"
    profile = profile_with(tmp_path, f"on_event = {json.dumps(command)}\non_event_timeout_s = 30.0\n")
    run = tmp_path / "run"
    try:
        with timed(interpreter_start("flexflip_cli.cli")) as t:
            r = flexflip("sweep", "--profile", profile, "--out", run, "--no-progress", *GRID)
        assert r.returncode == 0, r.stderr
        assert "notify" not in r.stderr and "notify_failed" not in [e["event"] for e in read_events(run)]
        assert t.within(0.0), t  # neither the 30 s timeout nor the detached child's minute
    finally:
        if pid_file.exists():
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


@pytest.mark.parametrize("stop", ["sigterm", "second_ctrl_c"])
def test_a_stop_signal_during_a_hanging_notification_kills_it_at_once(tmp_path, stop):
    pid_file = tmp_path / "pid"
    hang = tmp_path / "hang.py"
    hang.write_text(f"import os, sys, time\nsys.stdin.read()\nopen({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
                    "time.sleep(3600)\n")
    profile = profile_with(tmp_path, f"on_event = {json.dumps(f'{sys.executable} {hang}')}\non_event_timeout_s = 60.0\n")
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--profile", str(profile), "--out", str(run),
                             "--no-progress", *GRID], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not pid_file.exists() or not pid_file.read_text():
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read() if proc.poll() else "timed out"
            time.sleep(0.01)
        hung = psutil.Process(int(pid_file.read_text()))
        with timed() as t:
            if stop == "second_ctrl_c":
                proc.send_signal(signal.SIGINT)
                time.sleep(0.2)
            proc.send_signal(signal.SIGTERM if stop == "sigterm" else signal.SIGINT)
            _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        assert "Traceback" not in err and "interrupted after the run was recorded as finished" in err
        assert t.within(0.2 if stop == "second_ctrl_c" else 0.0), t  # not another 60 s timeout
        assert not hung.is_running() or hung.status() == psutil.STATUS_ZOMBIE
        kinds = [e["event"] for e in read_events(run)]
        assert kinds[-2:] == ["finish", "notify_failed"] and "abort" not in kinds, kinds
        assert "stop signal" in read_events(run)[-1]["reason"]
        r = flexflip("status", run, "--json")
        assert json.loads(r.stdout)["state"] == "finished", r.stdout
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if pid_file.exists() and pid_file.read_text() and psutil.pid_exists(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)
