"""Numeric options are finite and within their bounds before anything runs, and readers check
every option before they open a run (a reader maps the journal's index files beside it)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from helpers import invoke

from tests.synthetic import make_band_trials, write_run


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = write_run(tmp_path_factory.mktemp("numeric") / "run", make_band_trials(1))
    for index in run.glob("trials.sqlite-*"):
        index.unlink()  # as an archived run is: the journal alone
    return run


def listing(path: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in path.iterdir()}


@pytest.mark.parametrize("args", [
    ["fit", "{run}", "--method", "bnad"],
    ["fit", "{run}", "--threshold", "nan"],
    ["fit", "{run}", "--x-fraction", "inf"],
    ["fit", "{run}", "--n-boot", "-5"],
    ["fit", "{run}", "--method", "band", "--threshold", "1e308"],
    ["report", "{run}", "--out", "{tmp}/rep", "--n-boot", "-1"],
    ["status", "{run}", "--watch", "--interval-s", "inf"],
    ["calibrate-model", "{run}", "--profile", "{tmp}/none.toml", "--out", "{tmp}/c.toml", "--seed", "-1"],
])  # fmt: skip
def test_readers_check_options_before_opening_the_run(pristine, tmp_path, args):
    run = tmp_path / "run"
    shutil.copytree(pristine, run)
    before = listing(run)
    r = invoke(*[a.format(run=run, tmp=tmp_path) for a in args])
    assert r.exit_code == 2, r.output
    assert r.stderr.startswith("flexflip: error: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert listing(run) == before  # no trials.sqlite-shm / -wal either
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e308", "-0.5", "101"])
def test_the_worker_real_time_factor_is_finite_and_bounded(value):
    # Checked before the store is reached: this one is not listening, and is never asked.
    r = invoke("worker", "--store", "postgresql://flexflip@127.0.0.1:9/none", "--run", "r", "--dry-run",
               "--real-time-factor", value, "--no-progress")
    assert r.exit_code == 2, r.output
    assert r.stderr.strip() == f"flexflip: error: --real-time-factor must be between 0 and 100, got {float(value):g}"


@pytest.mark.parametrize("value", ["nan", "inf", "1e308", "0", "-1", "3601"])
def test_the_status_interval_is_finite_and_bounded(value):
    # Before the source is looked at: a shared run's watch never reaches its store either.
    for source in (["/nonexistent/run"], ["--store", "postgresql://flexflip@127.0.0.1:9/none", "--run", "r"]):
        r = invoke("status", *source, "--watch", "--interval-s", value)
        assert r.exit_code == 2, r.output
        assert r.stderr.strip() == f"flexflip: error: --interval-s must be > 0 and <= 3600 s, got {float(value):g}"


@pytest.mark.parametrize("args, said", [
    (["--target-slope", "1e308"], "--target-slope must be > 0 and <= 10 deg/mm, got 1e+308"),
    (["--target-slope", "nan"], "--target-slope must be > 0 and <= 10 deg/mm, got nan"),
    (["--target-theta", "inf"], "--target-theta must be > 0 and <= 90 deg, got inf"),
    (["--max-trials", str(10**12)], "--max-trials 1,000,000,000,000 is above the bound of 200,000 trials per run"),
])  # fmt: skip
def test_the_adaptive_targets_are_finite_and_bounded(tmp_path, args, said):
    for command in (["plan"], ["sweep", "--out", str(tmp_path / "run"), "--no-progress"]):
        r = invoke(*command, "--adaptive", *args)
        assert r.exit_code == 2 and r.stderr.strip() == f"flexflip: error: {said}", r.output
    assert not (tmp_path / "run").exists()
