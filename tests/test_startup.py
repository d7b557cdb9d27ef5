"""What each command imports: heavy libraries only where the command computes with them.

Behaviour, not timing: a fresh interpreter runs the command and reports the modules it loaded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from helpers import PAPER_PROFILE, ROOT

# Runs the real entry point, then writes sys.modules to the file named by FLEXFLIP_MODULES.
RUN_AND_LIST = """
import atexit, json, os, sys
atexit.register(lambda: open(os.environ["FLEXFLIP_MODULES"], "w").write(json.dumps(sorted(sys.modules))))
sys.argv = ["flexflip", *sys.argv[1:]]
from flexflip_cli.cli import main
main()
"""

HEAVY = ("numpy", "scipy", "pandas", "matplotlib", "cv2", "rtde_control", "rtde_receive", "serial")
ONE_TRIAL = ["--x", "60:60:10", "--z", "127:127:1", "--theta", "6:6:1", "--repeats", "1"]


def imported(tmp_path, *args: str) -> set[str]:
    out = tmp_path / "modules.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FLEXFLIP_MODULES": str(out)}
    r = subprocess.run([sys.executable, "-c", RUN_AND_LIST, *map(str, args)], cwd=tmp_path, env=env,
                       capture_output=True, text=True)
    assert r.returncode in (0, 2), r.stderr
    return {m.split(".")[0] for m in json.loads(out.read_text())}


def heavy(modules: set[str]) -> set[str]:
    return modules & set(HEAVY)


def test_help_imports_no_numpy(tmp_path):
    assert heavy(imported(tmp_path, "--help")) == set()
    assert heavy(imported(tmp_path, "sweep", "--help")) == set()


def test_planning_on_the_papers_rig_computes_no_mechanics(tmp_path):
    """The profile has [hand] and [mechanics] tables: validated, but no scipy for that; and a
    plan writes no run, so the journal's modules stay unloaded too."""
    mods = imported(tmp_path, "plan", "--profile", PAPER_PROFILE, *ONE_TRIAL)
    assert heavy(mods) == {"numpy"}
    assert not mods & {"sqlite3", "psutil", "pandas"}


def test_a_mock_sweep_imports_no_analysis_or_plotting_library(tmp_path):
    mods = imported(tmp_path, "sweep", "--out", tmp_path / "run", "--no-progress", *ONE_TRIAL)
    assert heavy(mods) == {"numpy"}


@pytest.mark.parametrize("plot", [False, True])
def test_fit_imports_matplotlib_only_to_plot(tmp_path, plot):
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--out", run, "--no-progress",
                    "--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "2"],
                   env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True, capture_output=True)
    args = ["fit", run, "--n-boot", "20"] + (["--plot", tmp_path / "figs"] if plot else [])
    mods = imported(tmp_path, *args)
    assert ("matplotlib" in mods) == plot
    assert {"numpy", "pandas"} <= mods and not mods & {"cv2", "rtde_control", "serial"}


def test_status_reads_the_journal_without_pandas_or_numpy(tmp_path):
    """`status` (and so every poll of `--watch`) counts rows in SQL: no frame library for that."""
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--out", run, "--no-progress", *ONE_TRIAL],
                   env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True, capture_output=True)
    for args in (["status", run], ["status", run, "--json"]):
        assert heavy(imported(tmp_path, *args)) == set()


def test_status_of_an_adaptive_run_reads_its_last_decision_without_numpy(tmp_path):
    """An adaptive run's status adds the design's latest decision, still without a frame library."""
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--adaptive", "--out", run, "--no-progress",
                    "--max-trials", "120", "--batch", "20"],
                   env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True, capture_output=True)
    for args in (["status", run], ["status", run, "--json"]):
        assert heavy(imported(tmp_path, *args)) == set()
    r = subprocess.run([sys.executable, "-m", "flexflip_cli", "status", run], env={**os.environ, "PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True)
    assert "design    batch " in r.stdout and "done (--max-trials 120 reached)" in r.stdout
