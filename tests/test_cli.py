import json

import pandas as pd
import pytest

from helpers import MOCK_PROFILE, PAPER_PROFILE, flexflip, invoke, tree

SMALL = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "2"]


def test_sweep_fit_export(tmp_path):
    run = tmp_path / "run"
    r = invoke("sweep", "--profile", MOCK_PROFILE, "--out", run, "--seed", 3, "--no-progress", *SMALL)
    assert r.exit_code == 0, r.output
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["n_trials"] == 3 * 4 * 4 * 2 and manifest["seed"] == 3 and manifest["order"] == "random"
    assert manifest["profile"]["name"] == "mock" and manifest["grid"]["x"] == [40, 80, 20]
    r = invoke("export", run, "--csv", tmp_path / "t.csv", "--parquet", tmp_path / "t.parquet")
    assert r.exit_code == 0, r.output
    csv, pq = pd.read_csv(tmp_path / "t.csv"), pd.read_parquet(tmp_path / "t.parquet")
    assert len(csv) == len(pq) == 96 and csv.trial_index.is_unique
    for col in ("trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome",
                "failure_mode", "success", "started_at", "duration_s"):  # fmt: skip
        assert col in csv.columns
    r = invoke("plan", "--profile", MOCK_PROFILE, *SMALL)
    assert r.exit_code == 0 and "96" in r.output and "rig time" in r.output


@pytest.mark.slow
def test_default_sweep_reproduces_the_papers_law(tmp_path):
    """The main job: the full 9100-trial default sweep on the built-in mock rig."""
    run = tmp_path / "full"
    r = flexflip("sweep", "--out", run, "--seed", 11, "--no-progress")
    assert r.returncode == 0, r.stderr
    r = flexflip("fit", run, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["n_trials"] == 9100 and out["n_configs"] == 1820 and out["threshold"] == 0.6
    law = out["law"]
    assert -1.0 <= law["slope_deg_per_mm"] <= -0.8
    assert abs(law["slope_deg_per_mm"] * 127 + law["intercept_deg"] - (-0.90 * 127 + 120.5)) <= 1.5
    assert out["x_interval_mm"] == [50, 70]
    assert set(out["feasible_per_x"]) == {"30", "40", "50", "60", "70", "80", "90"}
    assert sum(out["feasible_per_x"].values()) == out["n_feasible"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["sweep", "--x", "30:90:0"], "step must be > 0"),
        (["sweep", "--x", "30:90:-10"], "step must be > 0"),
        (["sweep", "--z", "135:116:1"], "reversed"),
        (["sweep", "--repeats", "0"], "repeats"),
        (["sweep", "--order", "spiral"], "--order"),
        (["sweep", "--profile", "{bad_toml}"], "malformed TOML"),
        (["sweep", "--profile", "{unknown_key}"], "arm.colour: unknown key"),
        (["sweep", "--profile", "{high_pressure}"], "regulators.p2_mpa"),
        (["sweep", "--profile", "{missing}"], "profile not found"),
        (["sweep", "--grid", "{missing}"], "grid file not found"),
        (["sweep", "--resume", "{missing}"], "run directory not found"),
        (["fit", "{missing}"], "does not exist"),
        (["fit", "{bad_csv}"], "theta_deg"),
        (["fit", "{bad_csv}", "--threshold", "0"], "threshold must be in (0, 1]"),  # options before the input is read
        (["export", "{missing}", "--csv", "{out_csv}"], "run directory not found"),
        (["sweep", "--nonsense"], "No such option"),
        (["plan", "--profile", "{low_table}"], "violation"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, args, message):
    text = MOCK_PROFILE.read_text()
    files = {
        "bad_toml": ("bad.toml", "name = 'x'\n[arm\n"),
        "unknown_key": ("unknown.toml", text.replace("[arm]\n", "[arm]\ncolour = 'red'\n")),
        "high_pressure": ("high.toml", text.replace("p2_mpa = 0.30", "p2_mpa = 0.60")),
        "low_table": ("low.toml", text.replace("min_tcp_height_mm = 105.0", "min_tcp_height_mm = 125.0")),
        "bad_csv": ("bad.csv", "x_mm,z_mm,success\n1,2,1\n"),
    }
    subs = {"missing": str(tmp_path / "missing"), "out_csv": str(tmp_path / "o.csv")}
    for key, (name, content) in files.items():
        (tmp_path / name).write_text(content)
        subs[key] = str(tmp_path / name)
    argv = [a.format(**subs) for a in args]
    if argv[0] == "sweep" and "--resume" not in argv:
        argv += ["--out", str(tmp_path / "run")]
    before = tree(tmp_path)
    r = flexflip(*argv)
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = [line for line in r.stderr.splitlines() if line.startswith("flexflip: error")]
    assert len(err) == 1 and message in err[0], r.stderr
    assert "Traceback" not in r.stderr
    assert tree(tmp_path) == before


def test_out_holding_a_run_is_refused_unchanged(tmp_path):
    run = tmp_path / "run"
    assert invoke("sweep", "--out", run, "--no-progress", *SMALL).exit_code == 0
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    r = flexflip("sweep", "--out", run, *SMALL)
    assert r.returncode == 2 and "already holds a run" in r.stderr
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_resume_refuses_new_grid_options(tmp_path):
    run = tmp_path / "run"
    assert invoke("sweep", "--out", run, "--no-progress", *SMALL).exit_code == 0
    r = flexflip("sweep", "--resume", run, "--x", "30:40:10")
    assert r.returncode == 2 and "--resume takes" in r.stderr
    r = flexflip("sweep", "--resume", run, "--no-progress")
    assert r.returncode == 0


def test_dry_run_keeps_the_real_profiles_limits(tmp_path):
    r = flexflip("sweep", "--profile", PAPER_PROFILE, "--dry-run", "--out", tmp_path / "dry", "--no-progress", *SMALL)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "dry" / "manifest.json").read_text())
    assert m["dry_run"] is True and m["profile"]["devices"]["arm"] == "ur_rtde"
    assert m["profile"]["safety"]["min_tcp_height_mm"] == 105.0


def test_sweep_and_trials_json_give_how_the_run_ended(tmp_path):
    import sqlite3

    r = invoke("sweep", "--out", tmp_path / "run", "--no-progress", "--json", *SMALL)
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert (doc["run"], doc["status"], doc["done"], doc["total"]) == (str(tmp_path / "run"), "finished", 96, 96)
    outcomes = dict(sqlite3.connect(tmp_path / "run" / "trials.sqlite").execute(
        "SELECT outcome, COUNT(*) FROM trials GROUP BY outcome").fetchall())
    assert doc["counts"] == {"success": 0, "failure": 0, "fault": 0, "excluded": 0, **outcomes}
    assert doc["success_rate"] == pytest.approx(outcomes.get("success", 0) / 96)
    assert doc["rig_time_s"] > 0
    r = invoke("trials", "--at", "60,127,6.2", "--repeats", "4", "--label", "v", "--out", tmp_path / "v",
               "--no-progress", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["total"] == 4
