"""Every result says where its outcomes came from: mock surrogate, mechanics dry run or rig."""

import json

import pandas as pd

from flexflip_cli.analysis.provenance import source_of_manifest
from helpers import MOCK_PROFILE, PAPER_PROFILE, invoke, tree

SMALL = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "2"]


def test_a_mock_sweep_is_labelled_as_the_surrogate_everywhere(tmp_path) -> None:
    run = tmp_path / "run"
    r = invoke("sweep", "--profile", MOCK_PROFILE, "--out", run, "--no-progress", *SMALL)
    assert r.exit_code == 0, r.output
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["outcome_source"] == "mock surrogate" and manifest["mock_rig"] is True
    r = invoke("fit", run, "--n-boot", 0)
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[0] == "source   mock surrogate"
    assert json.loads(invoke("fit", run, "--json", "--n-boot", 0).stdout)["source"] == "mock surrogate"
    assert json.loads(invoke("rates", run, "--json").stdout)["source"] == "mock surrogate"
    assert "outcomes from: mock surrogate" in invoke("table", run, "--pool").stdout
    r = invoke("export", run, "--csv", tmp_path / "t.csv")
    assert r.exit_code == 0, r.output
    csv = pd.read_csv(tmp_path / "t.csv")
    assert set(csv["outcome_source"]) == {"mock surrogate"}
    # A CSV carries its provenance on: fitting the export says where it came from.
    assert json.loads(invoke("fit", tmp_path / "t.csv", "--json", "--n-boot", 0).stdout)[
        "source"] == "mock surrogate"


def test_a_mechanics_dry_run_is_labelled_as_such(tmp_path) -> None:
    run = tmp_path / "mech"
    r = invoke("trials", "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics",
               "--at", "60,127,6.2", "--repeats", 5, "--label", "Kraft (160 gsm)", "--gsm", 160,
               "--out", run, "--no-progress")
    assert r.exit_code == 0, r.output
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["outcome_source"] == "mechanics dry run"
    assert manifest["profile"]["strip"]["gsm"] == 160


def test_gsm_on_the_surrogate_is_refused_with_nothing_written(tmp_path) -> None:
    for gsm in ("100", "nan", "inf", "-3"):
        r = invoke("trials", "--at", "60,127,6.2", "--repeats", 5, "--label", "x", "--gsm", gsm,
                   "--out", tmp_path / "v", "--no-progress")
        assert r.exit_code == 2, (gsm, r.output)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("flexflip: error:"), r.stderr
        assert tree(tmp_path) == []
    r = invoke("trials", "--at", "60,127,6.2", "--repeats", 5, "--label", "x", "--gsm", "100",
               "--out", tmp_path / "v", "--no-progress")
    assert "surrogate" in r.stderr


def test_older_manifests_get_their_source_from_the_profile() -> None:
    mock = {"profile": {"devices": {"arm": "mock", "judge": "mock"}, "outcome_model": "surrogate"}}
    assert source_of_manifest(mock) == "mock surrogate"
    real = {"profile": {"devices": {"arm": "ur_rtde", "judge": "vision"}}, "dry_run": False}
    assert source_of_manifest(real) == "rig"
    dry = {**real, "dry_run": True, "profile": {**real["profile"], "outcome_model": "mechanics"}}
    assert source_of_manifest(dry) == "mechanics dry run"
    assert source_of_manifest({}).startswith("unknown")
