"""A stop signal is a stop: after SIGTERM or a second Ctrl-C nothing but stop and vent is sent.

The sweep runs in its own process (a real signal, the real entry point) with the real
SerialRegulators on a pty whose bridge holds each SET's reply for 0.4 s, so the signal lands
while the driver waits for a reply: exactly where its `except Exception` used to take the stop
for a fault and retry the trial, sending SET again.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import ROOT, serial_profile
from tests.fakes.serial_fakes import PtyBridge, pty_bridge

pytestmark = pytest.mark.slow

GRID = ["--x", "60:70:10", "--z", "127", "--theta", "6", "--repeats", "1", "--no-progress"]




def sweep(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", *args, "--yes"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(predicate, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


@pytest.mark.parametrize("stop", ["sigterm", "second_ctrl_c"])
def test_a_stop_signal_during_a_held_reply_commands_nothing_but_vent(tmp_path, stop):
    bridge = PtyBridge(hold_s=0.4, hold_on=("SET",))
    run = tmp_path / "run"
    with pty_bridge(bridge) as port:
        profile = serial_profile(tmp_path, port)
        proc = sweep("--profile", str(profile), "--out", str(run), *GRID)
        held = "SET 1 "
        if stop == "second_ctrl_c":
            # The first Ctrl-C (finish this trial, then stop) while finger #1's SET is held...
            wait_for(lambda: any(line.startswith("SET 1 ") for line in bridge.received))
            proc.send_signal(signal.SIGINT)
            held = "SET 2 "  # ... and the second while finger #2's is.
        wait_for(lambda: any(line.startswith(held) for line in bridge.received))
        at_signal = len(bridge.received)  # the SET now waits for its reply in the driver
        proc.send_signal(signal.SIGTERM if stop == "sigterm" else signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        after = bridge.received[at_signal:]
        kpa = dict(bridge.kpa)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert after and set(after) == {"VENT"}, after  # no SET, no GET, only venting
    assert kpa == {1: 0.0, 2: 0.0}
    conn = sqlite3.connect(run / "trials.sqlite")
    attempts = conn.execute("SELECT trial_index, outcome FROM attempts").fetchall()
    assert attempts == [(0, "aborted")]
    assert conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 0
    conn.close()

    with pty_bridge(PtyBridge()) as port:
        # The run keeps its profile; only the name of this test's new pty differs.
        manifest = json.loads((run / "manifest.json").read_text())
        manifest["profile"]["regulators"]["serial"]["port"] = port
        (run / "manifest.json").write_text(json.dumps(manifest))
        proc = sweep("--resume", str(run), "--no-progress")
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    conn = sqlite3.connect(run / "trials.sqlite")
    assert [r[0] for r in conn.execute("SELECT trial_index FROM trials ORDER BY trial_index")] == [0, 1]


def _handles(pid: int, signum: int) -> bool:
    """Whether process `pid` has a handler for `signum` (Linux: SigCgt in /proc/PID/status)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(next(line.split()[1] for line in text.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(caught >> (signum - 1) & 1)


SIGNALS = {"ctrl_c": [signal.SIGINT], "sigterm": [signal.SIGTERM], "double_ctrl_c": [signal.SIGINT, signal.SIGINT]}


@pytest.mark.parametrize("stop", SIGNALS)
def test_a_stop_signal_at_any_moment_exits_130_without_a_traceback(tmp_path, stop):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    grid = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:6", "--repeats", "1", "--no-progress"]

    def start(name: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(tmp_path / name), *grid],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def started(proc: subprocess.Popen) -> float:
        """The moment the program handles SIGTERM (before it, the interpreter's start-up has it)."""
        while not _handles(proc.pid, signal.SIGTERM) and proc.poll() is None:
            time.sleep(0.001)
        return time.monotonic()

    whole = start("whole")
    t0 = started(whole)
    whole.communicate(timeout=120)
    length = time.monotonic() - t0
    assert whole.returncode == 0
    rng = random.Random(stop)
    # In its imports (the first 0.1 s), anywhere, and in the last trials.
    moments = ([rng.uniform(0.0, 0.1) for _ in range(4)] + [rng.uniform(0.0, length) for _ in range(4)]
               + [length - rng.uniform(0.0, 0.2) for _ in range(4)])
    landed = 0
    for i, at in enumerate(moments):
        proc = start(f"run{i}")
        t_start = started(proc)
        for n, signum in enumerate(SIGNALS[stop]):
            while time.monotonic() < t_start + at + 0.03 * n:
                pass
            if proc.poll() is not None:
                break
            proc.send_signal(signum)
            landed += n == 0
        _, err = proc.communicate(timeout=120)
        assert "Traceback" not in err, (at, err)
        if proc.returncode == 0:  # it had finished when the signal came: the run is whole
            continue
        assert proc.returncode == 130, (at, proc.returncode, err)
        assert err.strip().splitlines()[-1].startswith("flexflip: "), (at, err)
    assert landed >= 6  # most moments fell inside the program's life


SLOW_TYPER = """
import sys, time
class SlowTyper:
    def find_spec(self, name, path=None, target=None):
        if name == "typer":
            sys.stderr.write("importing typer\\n")
            sys.stderr.flush()
            time.sleep(1.0)
        return None
sys.meta_path.insert(0, SlowTyper())
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_while_typer_is_imported_exits_130_with_one_line(tmp_path, signum):
    (tmp_path / "sitecustomize.py").write_text(SLOW_TYPER)  # `import typer` takes a second here
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(tmp_path / "run"), *GRID],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr.readline() == "importing typer\n"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err)
    assert err.strip().splitlines() == ["flexflip: error: " + ("interrupted (Ctrl-C)" if signum == signal.SIGINT
                                                               else "terminated (SIGTERM)")], err
    assert not (tmp_path / "run").exists()


SLOW_DECISION = """
import sys, time
from flexflip_cli.adaptive import planner
real = planner.AdaptivePlanner.next_batch
def next_batch(self, store):
    if store.done_indices():  # each batch after the space-filling first one takes a minute here
        print("deciding", file=sys.stderr, flush=True)
        end = time.monotonic() + 60
        while time.monotonic() < end:
            sum(range(1000))
    return real(self, store)
planner.AdaptivePlanner.next_batch = next_batch
from flexflip_cli.entry import main  # the console script's way in and out
sys.argv = ["flexflip", *sys.argv[1:]]
main()
"""


@pytest.mark.parametrize("stop", ["ctrl_c", "sigterm"])
def test_a_stop_while_the_next_batch_is_chosen_ends_the_decision_at_once(tmp_path, stop):
    from helpers import interpreter_start, timed

    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", SLOW_DECISION, "sweep", "--adaptive", "--out", str(run),
                             "--max-trials", "160", "--no-progress"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.stderr.readline().strip() == "deciding")
        with timed(interpreter_start()) as t:
            proc.send_signal(signal.SIGINT if stop == "ctrl_c" else signal.SIGTERM)
            _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert t.within(0.0), t  # not the rest of the minute's decision
    state = json.loads(subprocess.run([sys.executable, "-m", "flexflip_cli", "status", str(run), "--json"], env=env,
                                      capture_output=True, text=True).stdout)
    assert state["state"] == ("stopped" if stop == "ctrl_c" else "interrupted"), state
    r = subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--resume", str(run), "--no-progress"], env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


SWALLOWED = """
import gc, signal, sys, weakref
from flexflip_cli.errors import Interrupted
from flexflip_cli.stop_control import ProcessSignals, StopControl

signals = ProcessSignals.installed()

class Thing:
    pass

thing = Thing()
ref = weakref.ref(thing, lambda _: signal.raise_signal(signal.%s))  # the handler runs in the callback
del thing
gc.collect()
print("after the callback", flush=True)
try:
    with StopControl().installed():
        print("a trial ran", flush=True)
except Interrupted as exc:
    print("stopped:", exc, flush=True)
"""


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_stop_that_lands_in_a_callback_is_not_lost_nor_printed(signame):
    """Python reports an exception raised in a weakref callback or `__del__` as "ignored" with a
    traceback and goes on: the stop must neither print one nor let the sweep run to its end."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", SWALLOWED % signame], env=env, capture_output=True, text=True,
                          timeout=60)
    assert "Traceback" not in done.stderr and "ignored" not in done.stderr, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "after the callback"
    assert "a trial ran" not in lines
    assert lines[-1].startswith("stopped: "), done.stdout
