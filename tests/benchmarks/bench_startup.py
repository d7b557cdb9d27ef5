"""Start-up of the commands a user waits on, against `python -c "import numpy"` in the same run.

Goals (issue 14): `flexflip --help` ≤ 2× and `flexflip plan --profile paper_ur10.toml` of one
trial ≤ 3× a fresh interpreter that imports numpy. Each figure is the median of several fresh
interpreters, taken in turn so that a change in the machine's load hits all of them alike.

Run: pytest tests/benchmarks/bench_startup.py -s
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "hardware_profiles" / "paper_ur10.toml"
ROUNDS = 7

COMMANDS = {
    "python -c 'import numpy'": ["-c", "import numpy"],
    "flexflip --help": ["-m", "flexflip_cli", "--help"],
    "flexflip plan --profile paper_ur10.toml (1 trial)": [
        "-m", "flexflip_cli", "plan", "--profile", str(PAPER),
        "--x", "60:60:10", "--z", "127:127:1", "--theta", "6:6:1", "--repeats", "1"],
    "flexflip status RUN": ["-m", "flexflip_cli", "status", "{run}"],
}
GOALS = {"flexflip --help": 2.0, "flexflip plan --profile paper_ur10.toml (1 trial)": 3.0}


def wall_s(args: list[str], cwd: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], cwd=cwd, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


@pytest.mark.benchmark
def test_startup_against_importing_numpy(tmp_path):
    run = tmp_path / "run"
    wall_s(["-m", "flexflip_cli", "sweep", "--out", str(run), "--no-progress", "--repeats", "1",
            "--x", "60:60:10", "--z", "127:127:1", "--theta", "6:6:1"], tmp_path)
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(ROUNDS):
        for name, args in COMMANDS.items():
            times[name].append(wall_s([a.replace("{run}", str(run)) for a in args], tmp_path))
    base = statistics.median(times["python -c 'import numpy'"])
    print()
    for name, ts in times.items():
        ratio = statistics.median(ts) / base
        goal = f"   (goal <= {GOALS[name]:g}x)" if name in GOALS else ""
        print(f"{name:55s} {statistics.median(ts):6.3f} s  {ratio:4.1f}x{goal}")
