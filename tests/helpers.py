"""Small shared pieces for the tests: a small grid, a run on the mock rig, CLI invocation."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from typer.testing import CliRunner

from flexflip_cli.cli import app
from flexflip_cli.grid import AxisRange, GridSpec

ROOT = Path(__file__).resolve().parents[1]
MOCK_PROFILE = ROOT / "hardware_profiles" / "mock.toml"
PAPER_PROFILE = ROOT / "hardware_profiles" / "paper_ur10.toml"


def small_grid(repeats: int = 3) -> GridSpec:
    return GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), repeats)


def invoke(*args: str, env: dict[str, str] | None = None):
    return CliRunner().invoke(app, [str(a) for a in args], env=env)


def flexflip(*args: str, **kw) -> subprocess.CompletedProcess:
    """Run the real entry point in a subprocess (what a user's shell would do)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "flexflip_cli", *map(str, args)], capture_output=True, text=True, env=env, **kw)


def tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


# Timing assertions. No test holds the code to a fixed number of seconds: a loaded machine can
# make anything slow. A test that checks a timeout is honoured (the call ends instead of hanging)
# compares the time it took with the waits it is meant to make plus a baseline measured in the
# same test, around the timed call, on the same machine at the same load.


def interpreter_start(*modules: str, then: str = "") -> Callable[[], float]:
    """A baseline: the wall time, when called, of a fresh interpreter importing `modules` (none:
    just starting) and running the statement `then`. A child process that does this work is
    timed against it; in-process waits are timed against a bare start, a measure of how slow the
    machine is right now."""
    code = "; ".join([f"import {m}" for m in modules] + ([then] if then else [])) or "pass"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}

    def measure() -> float:
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-c", code], check=True, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.monotonic() - t0

    return measure


@dataclass
class Timing:
    """What `timed` measured: the block's wall time and the larger of the two baselines."""

    elapsed_s: float = 0.0
    baseline_s: float = 0.0

    def within(self, waits_s: float, baselines: float = 4.0) -> bool:
        """True if the block took at most the waits it is meant to make, plus `baselines` times
        the baseline, plus 0.5 s for a thread or a pty to be scheduled."""
        return self.elapsed_s <= waits_s + baselines * self.baseline_s + 0.5


@contextmanager
def timed(baseline: Callable[[], float] | None = None) -> Iterator[Timing]:
    """Time the block; measure `baseline` (default: a bare interpreter start) before and after."""
    baseline = baseline or interpreter_start()
    timing = Timing()
    before = baseline()
    t0 = time.monotonic()
    try:
        yield timing
    finally:
        timing.elapsed_s = time.monotonic() - t0
        timing.baseline_s = max(before, baseline())


def docs_text() -> str:
    """README and every page of docs/, in the site's order: what the documentation says, wherever
    a passage lives."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return "\n\n".join(p.read_text() for p in pages)


def serial_profile(tmp_path: Path, port: str, timeout_s: float = 3.0, name: str = "serial_rig.toml") -> Path:
    """The mock rig with its regulators on the serial bridge at `port`, and a fast timing."""
    text = MOCK_PROFILE.read_text().replace('regulators = "mock"', 'regulators = "serial"')
    text = text.replace("readback_tolerance_mpa = 0.01\n",
                        f'readback_tolerance_mpa = 0.01\n\n[regulators.serial]\nport = "{port}"\ntimeout_s = {timeout_s}\n')
    for key in ("localize_s", "move_overhead_s", "fix_s", "flex_s", "judge_s", "reset_s"):
        text = "\n".join(f"{key} = 0.01" if line.startswith(f"{key} =") else line for line in text.splitlines()) + "\n"
    path = tmp_path / name
    path.write_text(text)
    return path
