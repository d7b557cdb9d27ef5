"""A real rig does not start by accident: at a terminal the plan (trials, rig time, devices) and a
question come before the first move; `--yes` skips it; without a terminal a real sweep needs
`--yes`. The mock rig (no profile) and dry runs are never asked about.

The real device here is the serial regulator bridge on a pty (tests/fakes/serial_fakes.py): what
it received says whether anything was commanded."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest

import helpers
from helpers import ROOT, flexflip, tree
from tests.fakes.serial_fakes import PtyBridge, pty_bridge

pytestmark = pytest.mark.slow

ONE = ["--x", "60:70:10", "--z", "127", "--theta", "6", "--repeats", "1", "--no-progress"]




def serial_profile(tmp_path: Path, port: str) -> Path:
    """The mock profile with real (serial) regulators and quick phases."""
    return helpers.serial_profile(tmp_path, port, timeout_s=2.0, name="rig.toml")


def at_a_terminal(args: list, answer: str | None, cwd: Path) -> tuple[int, str, str]:
    """Run flexflip with a pty as stdin; once stderr shows the question (if `answer`), answer it.
    (returncode, stdout, stderr)."""
    master, slave = os.openpty()
    tty.setraw(master)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", *map(str, args)], stdin=slave,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=cwd)
    os.close(slave)
    try:
        err = b""
        deadline = time.monotonic() + 60
        while answer is not None and b"Start moving the arm?" not in err and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            ready, _, _ = select.select([proc.stderr], [], [], 0.1)
            if ready:
                err += os.read(proc.stderr.fileno(), 4096)
        if answer is not None:
            os.write(master, (answer + "\n").encode())
        out, rest = proc.communicate(timeout=120)
        return proc.returncode, out.decode(), (err + rest).decode()
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()


def test_without_a_terminal_a_real_sweep_needs_yes_and_nothing_moves_or_is_written(tmp_path) -> None:
    bridge = PtyBridge()
    with pty_bridge(bridge) as port:
        prof = serial_profile(tmp_path, port)
        for command in (["sweep", "--profile", prof, "--out", tmp_path / "run", *ONE],
                        ["trials", "--at", "60,127,6", "--repeats", "2", "--label", "x", "--profile", prof,
                         "--out", tmp_path / "run", "--no-progress"]):
            r = flexflip(*command, stdin=subprocess.DEVNULL)
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and len(lines) == 1 and "--yes" in lines[0], r.stderr
            assert bridge.received == [] and tree(tmp_path) == ["rig.toml"]
        r = flexflip("sweep", "--profile", prof, "--out", tmp_path / "run", *ONE, "--yes", stdin=subprocess.DEVNULL)
        assert r.returncode == 0, r.stderr
        assert any(line.startswith("SET 2") for line in bridge.received)
        # Resuming a real run asks again: without a terminal and --yes it is refused, the run untouched.
        def files() -> dict:
            return {p: (tmp_path / "run" / p).stat().st_mtime_ns for p in tree(tmp_path / "run")
                    if not p.endswith(("-shm", "-wal"))}

        before = files()
        sent = list(bridge.received)
        r = flexflip("sweep", "--resume", tmp_path / "run", "--no-progress", stdin=subprocess.DEVNULL)
        assert r.returncode == 2 and "--yes" in r.stderr and bridge.received == sent
        assert files() == before


def test_at_a_terminal_the_plan_is_shown_and_no_starts_nothing(tmp_path) -> None:
    bridge = PtyBridge()
    with pty_bridge(bridge) as port:
        prof = serial_profile(tmp_path, port)
        code, out, err = at_a_terminal(["sweep", "--profile", prof, "--out", "run", *ONE], "n", tmp_path)
        assert code == 2 and "not started" in err.splitlines()[-1], err
        assert bridge.received == [] and tree(tmp_path) == ["rig.toml"]
        head = err[:err.index("Start moving the arm?")]
        assert "flexflip: sweep on a real rig (profile mock)" in head and f"  profile    {prof}" in head
        assert "  trials     2" in head and "  rig time   ≈ 0:00:" in head
        assert "regulators serial" in head and "judge mock" in head and "arm mock" in head
        assert all(len(line) <= 80 for line in head.splitlines() if not line.startswith("  profile "))

        code, out, err = at_a_terminal(["sweep", "--profile", prof, "--out", "run", *ONE], "y", tmp_path)
        assert code == 0 and "finished: 2/2 trials" in err, err
        assert any(line.startswith("SET 2") for line in bridge.received)

        # --yes at a terminal: no question.
        code, out, err = at_a_terminal(["sweep", "--profile", prof, "--out", "run2", *ONE, "--yes"], None, tmp_path)
        assert code == 0 and "Start moving" not in err, err


def test_the_mock_rig_and_a_dry_run_are_never_asked_about(tmp_path) -> None:
    for name, extra in (("mock", []), ("dry", ["--profile", ROOT / "hardware_profiles" / "paper_ur10.toml", "--dry-run"])):
        code, out, err = at_a_terminal(["sweep", "--out", name, *ONE, *extra], None, tmp_path)
        assert code == 0 and "Start moving" not in err, err
