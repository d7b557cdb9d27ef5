"""Each device's preconditions are checked before the run is created and before anything moves.

Real drivers on a pty bridge and a local socket: a refused start has sent nothing to either.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import tty
from pathlib import Path

import pytest

from helpers import MOCK_PROFILE, ROOT, flexflip, tree
from tests.fakes.listeners import unused_loopback_host
from tests.fakes.serial_fakes import PtyBridge, pty_bridge

pytestmark = pytest.mark.slow

ONE = ["--x", "60", "--z", "127", "--theta", "6", "--repeats", "1", "--no-progress"]


def profile(tmp_path: Path, *, judge: str = "mock", port: str | None = None, arm_host: str | None = None) -> Path:
    text = MOCK_PROFILE.read_text().replace('judge = "mock"', f'judge = "{judge}"')
    if port is not None:
        text = text.replace('regulators = "mock"', 'regulators = "serial"')
        text = text.replace("readback_tolerance_mpa = 0.01\n",
                            f'readback_tolerance_mpa = 0.01\n\n[regulators.serial]\nport = "{port}"\ntimeout_s = 2.0\n')
    if arm_host is not None:
        text = text.replace('arm = "mock"', 'arm = "ur_rtde"').replace('host = "127.0.0.1"', f'host = "{arm_host}"')
    for key in ("localize_s", "move_overhead_s", "fix_s", "flex_s", "judge_s", "reset_s"):
        text = "\n".join(f"{key} = 0.01" if line.startswith(f"{key} =") else line for line in text.splitlines()) + "\n"
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: ") and "Traceback" not in stderr, stderr
    return lines[0]


def test_the_operator_judge_without_a_terminal_is_refused_before_anything(tmp_path):
    bridge = PtyBridge()
    with pty_bridge(bridge) as port:
        prof = profile(tmp_path, judge="operator", port=port)
        r = flexflip("sweep", "--profile", prof, "--out", tmp_path / "run", *ONE, stdin=subprocess.DEVNULL)
    assert r.returncode == 2
    assert "needs a terminal" in one_error_line(r.stderr)
    assert bridge.received == []  # the regulators were not even opened (no VENT), nothing moved
    assert tree(tmp_path) == ["rig.toml"]


def test_the_terminal_is_checked_before_the_arm_is_contacted(tmp_path):
    # Nothing listens at the arm's address: contacting it would be exit 3, "nothing listening".
    prof = profile(tmp_path, judge="operator", arm_host=unused_loopback_host())
    r = flexflip("trials", "--at", "60,127,6", "--repeats", "2", "--label", "x", "--profile", prof,
                 "--out", tmp_path / "run", "--no-progress", stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "needs a terminal" in one_error_line(r.stderr)
    assert tree(tmp_path) == ["rig.toml"]


def test_an_unreachable_arm_is_found_before_the_run_is_created(tmp_path):
    host = unused_loopback_host()
    r = flexflip("sweep", "--profile", profile(tmp_path, arm_host=host), "--out", tmp_path / "run", *ONE)
    assert r.returncode == 3 and f"nothing listening at {host}" in one_error_line(r.stderr)
    assert tree(tmp_path) == ["rig.toml"]


def test_a_missing_serial_port_is_a_hardware_precondition(tmp_path):
    missing = tmp_path / "ttyUSB9"
    r = flexflip("sweep", "--profile", profile(tmp_path, port=str(missing)), "--out", tmp_path / "run", *ONE)
    assert r.returncode == 3 and f"serial port {missing} does not exist" in one_error_line(r.stderr)
    assert tree(tmp_path) == ["rig.toml"]


def test_digital_input_judge_needs_the_ur_arm(tmp_path):
    prof = profile(tmp_path, judge="digital_input")
    prof.write_text(prof.read_text() + "\n[judge.digital_input]\nbit = 3\n")
    r = flexflip("sweep", "--profile", prof, "--out", tmp_path / "run", *ONE)
    assert r.returncode == 2 and "ur_rtde" in one_error_line(r.stderr)
    assert tree(tmp_path) == ["rig.toml"]


def test_resuming_without_a_terminal_is_refused_before_anything_moves(tmp_path):
    bridge = PtyBridge()
    with pty_bridge(bridge) as port:
        prof = profile(tmp_path, judge="operator", port=port)
        run = tmp_path / "run"
        answered = _at_a_terminal(["sweep", "--profile", str(prof), "--out", str(run), "--x", "60:70:10", "--z", "127",
                                   "--theta", "6", "--repeats", "1", "--no-progress", "--yes"], answer="s")
        assert answered.returncode == 130, answered.stderr  # one trial judged, then Ctrl-C
        before = list(bridge.received)
        r = flexflip("sweep", "--resume", run, "--no-progress", stdin=subprocess.DEVNULL)
        assert bridge.received == before
    assert r.returncode == 2 and "needs a terminal" in one_error_line(r.stderr)
    assert json.loads((run / "manifest.json").read_text())["n_trials"] == 2
    conn = sqlite3.connect(run / "trials.sqlite")
    assert conn.execute("SELECT trial_index, outcome FROM trials").fetchall() == [(0, "success")]
    conn.close()


def _at_a_terminal(args: list[str], answer: str) -> subprocess.CompletedProcess:
    """Run flexflip with a pty as stdin; at the operator's first prompt press Ctrl-C (finish this
    trial, then stop) and answer it."""
    import select
    import signal
    import time

    master, slave = os.openpty()
    tty.setraw(master)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", *args], stdin=slave, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)
    os.close(slave)
    try:
        deadline = time.monotonic() + 60
        out = b""
        while b"success [s]" not in out and time.monotonic() < deadline:
            ready, _, _ = select.select([proc.stdout], [], [], 0.1)
            if ready:
                out += os.read(proc.stdout.fileno(), 4096)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
        os.write(master, (answer + "\n").encode())
        rest, err = proc.communicate(timeout=60)
        return subprocess.CompletedProcess(args, proc.returncode, out + rest, err.decode())
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
