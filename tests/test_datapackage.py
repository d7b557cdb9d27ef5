"""flexflip export RUN --package DIR: a Frictionless data package, validated with frictionless itself."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pandas as pd
import pytest
from frictionless import validate
from helpers import MOCK_PROFILE, invoke, tree

from flexflip_cli.backends.judges import FAILURE_MODES


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "r"
    r = invoke("sweep", "--x", "40:80:20", "--z", "118:132:2", "--theta", "0:12:3", "--repeats", "2",
               "--profile", MOCK_PROFILE, "--seed", "3", "--out", out)
    assert r.exit_code == 0, r.output
    return out


def _journal(run: Path, table: str) -> pd.DataFrame:
    conn = sqlite3.connect(run / "trials.sqlite")
    try:
        return pd.read_sql_query(f"SELECT * FROM {table}", conn)
    finally:
        conn.close()


def test_package_validates_and_holds_the_journal(run_dir: Path, tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    r = invoke("export", run_dir, "--package", pkg)
    assert r.exit_code == 0, r.output
    report = validate(str(pkg / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])
    desc = json.loads((pkg / "datapackage.json").read_text())
    res = {x["name"]: x for x in desc["resources"]}
    trials = res["trials"]["schema"]
    assert trials["primaryKey"] == ["trial_index"]
    fields = {f["name"]: f for f in trials["fields"]}
    assert fields["x_mm"]["type"] == "number" and fields["x_mm"]["unit"] == "mm"
    assert fields["theta_deg"]["unit"] == "deg" and fields["trial_index"]["type"] == "integer"
    assert set(fields["outcome"]["constraints"]["enum"]) >= {"success", "failure", "fault", "excluded"}
    assert set(fields["failure_mode"]["constraints"]["enum"]) >= set(FAILURE_MODES)
    assert fields["success"]["constraints"]["enum"] == [0, 1]
    assert {"attempts", "manifest", "trials-parquet", "attempts-parquet", "readme"} <= set(res)
    assert any(x["path"].startswith("figures/") and x["path"].endswith(".svg") for x in desc["resources"])
    for x in desc["resources"]:
        assert (pkg / x["path"]).is_file()
    # The tables are the journal's rows, in CSV and in Parquet.
    want = _journal(run_dir, "trials").sort_values("trial_index").reset_index(drop=True)
    for got in (pd.read_csv(pkg / "data" / "trials.csv"), pd.read_parquet(pkg / "data" / "trials.parquet")):
        assert list(got.columns) == [*want.columns, "outcome_source"] and len(got) == len(want)
        assert set(got["outcome_source"]) == {"mock surrogate"}  # every row: a synthetic package says so
        assert (got["trial_index"].to_numpy() == want["trial_index"].to_numpy()).all()
        assert (got["outcome"].astype(str).to_numpy() == want["outcome"].to_numpy()).all()
        assert got["x_mm"].to_numpy() == pytest.approx(want["x_mm"].to_numpy())
    assert json.loads((pkg / "manifest.json").read_text()) == json.loads((run_dir / "manifest.json").read_text())
    readme = (pkg / "README.md").read_text()
    assert "trial_index" in readme and "datapackage.json" in readme
    assert "`outcome_source`" in readme and fields["outcome_source"]["type"] == "string"
    # The mock rig's outcomes are simulated: neither the README nor the descriptor reads as measured.
    assert "- outcomes: mock surrogate, simulated by flexflip's mock rig: not a measurement" in readme
    assert "dry run (mock devices): False" not in readme
    assert "- devices: arm mock, regulators mock, camera mock, localizer mock, judge mock" in readme
    assert "not a measurement" in desc["description"]


def test_package_of_a_dry_run_says_every_device_was_a_mock(tmp_path: Path) -> None:
    from helpers import PAPER_PROFILE

    run, pkg = tmp_path / "r", tmp_path / "pkg"
    r = invoke("trials", "--at", "60,127,6.2", "--repeats", "4", "--label", "dry", "--profile", PAPER_PROFILE,
               "--dry-run", "--outcome-model", "mechanics", "--out", run)
    assert r.exit_code == 0, r.output
    assert invoke("export", run, "--package", pkg).exit_code == 0
    readme = (pkg / "README.md").read_text()
    assert "- outcomes: mechanics dry run, simulated by flexflip's mock rig: not a measurement" in readme
    assert "--dry-run (every device a mock)" in readme and "arm mock" in readme
    assert set(pd.read_csv(pkg / "data" / "trials.csv")["outcome_source"]) == {"mechanics dry run"}


def test_the_schema_catches_a_row_outside_its_enumerations(run_dir: Path, tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    assert invoke("export", run_dir, "--package", pkg).exit_code == 0
    csv = pkg / "data" / "trials.csv"
    df = pd.read_csv(csv, dtype=str, keep_default_na=False)
    df.loc[0, "outcome"] = "maybe"
    df.loc[1, "trial_index"] = df.loc[2, "trial_index"]
    df.to_csv(csv, index=False)
    report = validate(str(pkg / "datapackage.json"))
    kinds = {e[0] for e in report.flatten(["type"])}
    assert not report.valid and {"constraint-error", "primary-key"} <= kinds


@pytest.mark.parametrize("case", ["exists", "empty-exists", "no-parent", "with-csv", "no-run"])
def test_package_refusals_exit_2_and_write_nothing(run_dir: Path, tmp_path: Path, case: str) -> None:
    target = tmp_path / "pkg"
    run = run_dir
    extra: list[str] = []
    if case == "exists":
        target.mkdir()
        (target / "keep.txt").write_text("mine")
    elif case == "empty-exists":
        target.mkdir()
    elif case == "no-parent":
        target = tmp_path / "missing" / "pkg"
    elif case == "with-csv":
        extra = ["--csv", str(tmp_path / "t.csv")]
    else:
        run = tmp_path / "no-run"
    before = tree(tmp_path)
    r = invoke("export", run, "--package", target, *extra)
    assert r.exit_code == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error: ")
    assert tree(tmp_path) == before
