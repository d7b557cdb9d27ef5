"""A stop signal is a stop: after SIGTERM or a second Ctrl-C nothing but stop and vent is sent.

The sweep runs in its own process (a real signal, the real entry point) with the real
SerialRegulators on a pty whose bridge holds each SET's reply for 0.4 s, so the signal lands
while the driver waits for a reply: exactly where its `except Exception` used to take the stop
for a fault and retry the trial, sending SET again.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import MOCK_PROFILE, ROOT
from tests.fakes.serial_fakes import PtyBridge, pty_bridge

pytestmark = pytest.mark.slow

GRID = ["--x", "60:70:10", "--z", "127", "--theta", "6", "--repeats", "1", "--no-progress"]


def serial_profile(tmp_path: Path, port: str) -> Path:
    """The mock rig with its regulators on the serial bridge at `port`, and a fast timing."""
    text = MOCK_PROFILE.read_text().replace('regulators = "mock"', 'regulators = "serial"')
    text = text.replace("readback_tolerance_mpa = 0.01\n",
                        f'readback_tolerance_mpa = 0.01\n\n[regulators.serial]\nport = "{port}"\ntimeout_s = 3.0\n')
    for key in ("localize_s", "move_overhead_s", "fix_s", "flex_s", "judge_s", "reset_s"):
        text = "\n".join(f"{key} = 0.01" if line.startswith(f"{key} =") else line for line in text.splitlines()) + "\n"
    path = tmp_path / "serial_rig.toml"
    path.write_text(text)
    return path


def sweep(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", *args], env=env,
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
