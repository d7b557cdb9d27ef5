"""flexflip exclude: a trial taken out after the fact, journaled, honoured by every analysis."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time

import pandas as pd
import pytest
from helpers import ROOT, invoke

from flexflip_cli.store import exclude_trials as record

GRID = ["--x", "50:70:10", "--z", "124:130:2", "--theta", "4:8:2", "--repeats", "3", "--no-progress"]


def _journal_rows(run, table):
    conn = sqlite3.connect(run / "trials.sqlite")
    try:
        return conn.execute(f"SELECT * FROM {table} ORDER BY 1").fetchall()
    except sqlite3.OperationalError:
        return []
    finally:
        conn.close()


@pytest.fixture()
def run(tmp_path):
    out = tmp_path / "run"
    r = invoke("sweep", *GRID, "--seed", "2", "--out", out)
    assert r.exit_code == 0, r.output
    return out


def test_an_excluded_trial_is_left_out_of_rates_fits_tables_reports_and_exports(run, tmp_path):
    raw = _journal_rows(run, "trials")
    trials = pd.DataFrame(raw, columns=[
        c[1] for c in sqlite3.connect(run / "trials.sqlite").execute("PRAGMA table_info(trials)")])
    first = trials.iloc[0]
    same = trials[(trials.x_mm == first.x_mm) & (trials.z_mm == first.z_mm) & (trials.theta_deg == first.theta_deg)]
    before_fit = json.loads(invoke("fit", run, "--json", "--n-boot", "0").stdout)

    r = invoke("exclude", run, "--trial", int(first.trial_index), "--reason", "strip slipped off the table")
    assert r.exit_code == 0, r.output
    assert r.stdout == f"excluded: trial {first.trial_index} of {run} (strip slipped off the table)\n"
    (row,) = _journal_rows(run, "exclusions")
    assert row[1:4] == (first.trial_index, "exclude", "strip slipped off the table") and "@" in row[4] and row[5]
    assert _journal_rows(run, "trials") == raw  # no trial row changed or deleted

    rates = invoke("rates", run, "--json")
    assert "1 trial excluded after the fact" in rates.stderr
    cell = next(c for c in json.loads(rates.stdout)["configurations"]
                if (c["x_mm"], c["z_mm"], c["theta_deg"]) == (first.x_mm, first.z_mm, first.theta_deg))
    assert (cell["n"], cell["successes"]) == (len(same) - 1, int(same.success.sum()) - int(first.success))
    fit = invoke("fit", run, "--json", "--n-boot", "0")
    assert json.loads(fit.stdout)["n_trials"] == before_fit["n_trials"] - 1 and "excluded" in fit.stderr
    table = json.loads(invoke("table", run, "--pool", "--json").stdout)[0]
    assert table["trials"] == len(trials) - 1
    status = json.loads(invoke("status", run, "--json").stdout)
    assert (status["excluded"], status["successes"] + status["failures"]) == (1, len(trials) - 1)
    assert invoke("export", run, "--csv", tmp_path / "t.csv").exit_code == 0
    exported = pd.read_csv(tmp_path / "t.csv").set_index("trial_index")
    assert exported.loc[first.trial_index, "outcome"] == "excluded"
    assert exported.loc[first.trial_index, "recorded_outcome"] == first.outcome
    assert exported.loc[first.trial_index, "exclusion_reason"] == "strip slipped off the table"
    assert (exported["outcome"] == "excluded").sum() == 1 and len(exported) == len(trials)
    page = invoke("report", run, "--out", tmp_path / "r.html", "--n-boot", "0")
    assert page.exit_code == 0, page.output
    assert "strip slipped off the table" in (tmp_path / "r.html").read_text(encoding="utf-8")

    # Undone: counted again, and the journal keeps both rows.
    r = invoke("exclude", run, "--trial", int(first.trial_index), "--undo", "--reason", "it was the next one")
    assert r.exit_code == 0, r.output
    assert [x[2] for x in _journal_rows(run, "exclusions")] == ["exclude", "include"]
    assert json.loads(invoke("fit", run, "--json", "--n-boot", "0").stdout)["n_trials"] == before_fit["n_trials"]


@pytest.mark.parametrize(("args", "message"), [
    (["--trial", "0", "--reason", "again"], "already excluded"),
    (["--trial", "100000", "--reason", "x"], "the run has trials 0 to"),
    (["--trial", "-1", "--reason", "x"], "the run has trials 0 to"),
    (["--trial", "2"], "--reason"),
    (["--trial", "3", "--undo"], "not excluded"),
    (["--trial", "4", "--trial", "4", "--reason", "x"], "given twice"),
])
def test_bad_exclusions_exit_2_in_one_line_and_write_nothing(run, args, message):
    assert invoke("exclude", run, "--trial", "0", "--reason", "first").exit_code == 0
    before = _journal_rows(run, "exclusions")
    r = invoke("exclude", run, *args)
    assert r.exit_code == 2 and r.stdout == "" and r.stderr.count("\n") == 1
    assert r.stderr.startswith("flexflip: error: ") and message in r.stderr
    assert _journal_rows(run, "exclusions") == before


def test_exclude_of_a_missing_run_exits_2(tmp_path):
    r = invoke("exclude", tmp_path / "nothing", "--trial", "0", "--reason", "x")
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and not (tmp_path / "nothing").exists()


def test_exclude_beside_a_running_sweep_in_another_process(tmp_path):
    """The sweep keeps writing, loses nothing and finishes; the exclusion is in the journal."""
    run = tmp_path / "live"
    grid = ["--x", "30:90:2", "--z", "116:135:1", "--theta", "0:12:1", "--repeats", "5"]  # 40 300 trials
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", *grid, "--out", str(run), "--no-progress"],
                            env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while len(_journal_rows(run, "trials") if (run / "trials.sqlite").exists() else []) < 20:
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep did not start"
            time.sleep(0.05)
        with pytest.raises(Exception, match="not run yet"):
            record(run, [40_299], "not yet")
        active = record(run, [0, 7], "camera bumped")
        assert proc.poll() is None, "the sweep ended before the exclusion: the test raced nothing"
        assert set(active) == {0, 7}
    finally:
        _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert len(_journal_rows(run, "trials")) == 40_300
    status = json.loads(invoke("status", run, "--json").stdout)
    assert (status["state"], status["done"], status["excluded"]) == ("finished", 40_300, 2)


def test_a_package_of_a_run_with_exclusions_describes_them_and_validates(run, tmp_path):
    from frictionless import validate

    assert invoke("exclude", run, "--trial", "1", "--reason", "bumped camera").exit_code == 0
    pkg = tmp_path / "pkg"
    assert invoke("export", run, "--package", pkg).exit_code == 0
    report = validate(str(pkg / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])
    fields = {f["name"]: f for f in json.loads((pkg / "datapackage.json").read_text())["resources"][0]["schema"]["fields"]}
    assert "recorded" in fields["recorded_outcome"]["description"] and "excluded" in fields["exclusion_reason"]["description"]
    rows = pd.read_csv(pkg / "data" / "trials.csv").set_index("trial_index")
    assert (rows.loc[1, "outcome"], rows.loc[1, "exclusion_reason"]) == ("excluded", "bumped camera")
