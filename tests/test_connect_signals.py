"""A signal while the UR connection check runs: its child process never outlives the command.

The controller is a local listener that answers the RTDE handshake and then stalls, so the
connection check's child waits inside ur_rtde's constructor; the command runs as a real process
and gets a real signal.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import MOCK_PROFILE, ROOT
from tests.fakes.listeners import tcp_listener

pytestmark = pytest.mark.slow


def ur_profile(tmp_path: Path, host: str) -> Path:
    """The mock rig with a real UR arm at `host` and a connect timeout far longer than the test."""
    text = MOCK_PROFILE.read_text().replace('arm = "mock"', 'arm = "ur_rtde"')
    text = text.replace('host = "127.0.0.1"\nconnect_timeout_s = 2.0', f'host = "{host}"\nconnect_timeout_s = 50.0')
    assert host in text
    path = tmp_path / "ur_rig.toml"
    path.write_text(text)
    return path


def checking_children(pid: int) -> list[int]:
    """Processes whose parent is `pid` and that run the connection check (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"flexflip-rehearsal" in cmdline:
            found.append(int(entry.name))
    return found


def holds_a_socket(pid: int) -> bool:
    """Whether `pid` has a socket open: the child is inside ur_rtde's constructor, connected."""
    try:
        return any(os.readlink(fd).startswith("socket:") for fd in Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return False


def alive(pid: int) -> bool:
    """Running (a zombie, killed and waiting to be reaped by its new parent, is not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize(("command", "sig"), [
    ("check", signal.SIGTERM),
    ("sweep", signal.SIGTERM),
    ("sweep", signal.SIGKILL),  # no clean-up can run: the child must die with its parent
])
def test_a_signal_during_the_connection_check_leaves_no_child(tmp_path, command, sig):
    with tcp_listener("rtde") as host:
        profile = ur_profile(tmp_path, host)
        args = ["check", "--profile", str(profile)] if command == "check" else [
            "sweep", "--profile", str(profile), "--out", str(tmp_path / "run"),
            "--x", "60", "--z", "127", "--theta", "6", "--repeats", "1", "--no-progress", "--yes"]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", *args], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        children: list[int] = []
        while not children:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() is not None else "no check"
            children = checking_children(proc.pid)
            time.sleep(0.02)
        while not any(holds_a_socket(c) for c in children):  # waiting on the stalled controller
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
        deadline = time.monotonic() + 30  # room for a loaded machine: it dies at once when it can
        while any(alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(c) for c in children), "the connection check's child outlived the command"
    if sig == signal.SIGTERM:
        assert proc.returncode == 130
        errors = [line for line in err.splitlines() if line.startswith("flexflip: error: ")]
        assert len(errors) == 1 and "Traceback" not in err, err
        if command == "check":
            assert err.strip().splitlines() == errors
