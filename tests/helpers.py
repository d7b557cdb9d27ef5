"""Small shared pieces for the tests: a small grid, a run on the mock rig, CLI invocation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from flexflip_cli.cli import app
from flexflip_cli.grid import AxisRange, GridSpec

ROOT = Path(__file__).resolve().parents[1]
MOCK_PROFILE = ROOT / "hardware_profiles" / "mock.toml"
PAPER_PROFILE = ROOT / "hardware_profiles" / "paper_ur10.toml"


def small_grid(repeats: int = 3) -> GridSpec:
    return GridSpec(AxisRange(40, 80, 20), AxisRange(120, 132, 4), AxisRange(0, 12, 4), repeats)


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def flexflip(*args: str, **kw) -> subprocess.CompletedProcess:
    """Run the real entry point in a subprocess (what a user's shell would do)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "flexflip_cli", *map(str, args)], capture_output=True, text=True, env=env, **kw)


def tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []
