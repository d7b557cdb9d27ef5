"""fit, rates and report on several runs: pooled when grid, profile and outcome source agree,
refused in one line when not, one result per run with --by run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers import PAPER_PROFILE, docs_text, invoke, tree
from tests.synthetic import PlantedBand, make_band_trials, write_run

SMALL = ["--x", "50:70:10", "--z", "120:130:2", "--theta", "0:12:2", "--repeats", "2", "--no-progress"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two days of one grid (the second with a sentinel and an excluded trial), one run of a
    wider grid, one of another profile."""
    root = tmp_path_factory.mktemp("pool")
    made = {"day1": ["--seed", "1"], "day2": ["--seed", "2", "--sentinel", "60,126,6", "--sentinel-every", "10"],
            "wider": ["--z", "120:132:2"], "dry": ["--profile", str(PAPER_PROFILE), "--dry-run"]}
    for name, extra in made.items():
        res = invoke("sweep", *SMALL, *extra, "--out", root / name)
        assert res.exit_code == 0, res.output
    assert invoke("exclude", root / "day2", "--trial", "4", "--reason", "strip slipped").exit_code == 0
    return {name: root / name for name in made}


def _fit(*args) -> dict:
    res = invoke("fit", *args, "--n-boot", "0", "--json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_fit_pools_the_trials_each_run_counts_alone(runs) -> None:
    one, two = _fit(runs["day1"]), _fit(runs["day2"])
    pooled = _fit(runs["day1"], runs["day2"])
    # Each run alone leaves out its sentinel and excluded trials; the pool counts exactly theirs.
    assert pooled["n_trials"] == one["n_trials"] + two["n_trials"]
    assert pooled["pooled"] == {"runs": [str(runs["day1"]), str(runs["day2"])],
                                "counted_trials": [one["n_trials"], two["n_trials"]],
                                "agree_on": ["grid", "profile", "outcome source"]}
    assert "pooled" not in one
    text = invoke("fit", runs["day1"], runs["day2"], "--n-boot", "0")
    assert text.stdout.splitlines()[0] == (f"pooled   2 runs of one grid, profile and outcome source: "
                                           f"{one['n_trials']} + {two['n_trials']} trials")
    assert "1 trial excluded after the fact" in text.stderr
    rates = json.loads(invoke("rates", runs["day1"], runs["day2"], "--json").stdout)
    assert sum(r["n"] for r in rates["configurations"]) == pooled["n_trials"]
    assert rates["pooled"]["counted_trials"] == pooled["pooled"]["counted_trials"]
    assert json.loads(invoke("rates", runs["day1"], "--json").stdout)["pooled"] is None


def test_by_run_gives_each_runs_own_fit(runs) -> None:
    doc = _fit(runs["day1"], runs["wider"], "--by", "run")
    assert [r["run"] for r in doc["runs"]] == [str(runs["day1"]), str(runs["wider"])]
    for r, run in zip(doc["runs"], ("day1", "wider")):
        alone = _fit(runs[run])
        assert r["law"]["slope_deg_per_mm"] == alone["law"]["slope_deg_per_mm"] and r["n_trials"] == alone["n_trials"]
    text = invoke("fit", runs["day1"], runs["wider"], "--by", "run", "--n-boot", "0").stdout
    assert [line for line in text.splitlines() if line.startswith("run ")] == [
        f"run      {runs['day1']}", f"run      {runs['wider']}"]
    per_run = json.loads(invoke("rates", runs["day1"], runs["dry"], "--by", "run", "--json").stdout)
    assert {r["run"] for r in per_run["configurations"]} == {str(runs["day1"]), str(runs["dry"])}


def test_report_pools_into_one_page_or_writes_one_per_run(runs, tmp_path) -> None:
    res = invoke("report", runs["day1"], runs["day2"], "--n-boot", "0", "-o", tmp_path / "both.html")
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0].startswith("pooled   2 runs of one grid, profile and outcome source: ")
    page = (tmp_path / "both.html").read_text()
    assert "flexflip report: pooled: day1 + day2" in page and "<b>Pooled</b>: 2 runs" in page
    res = invoke("report", runs["day1"], runs["wider"], "--by", "run", "--n-boot", "0", "-o", tmp_path / "each")
    assert res.exit_code == 0, res.output
    assert [p for p in tree(tmp_path / "each") if p.endswith(".html")] == ["day1/report.html", "wider/report.html"]
    assert res.stdout.splitlines() == [f"wrote {tmp_path / 'each' / name / 'report.html'}" for name in ("day1", "wider")]


@pytest.mark.parametrize(("command", "other", "why"), [
    ("fit", "wider", "another grid"), ("fit", "dry", "another profile"), ("fit", "day1", "given twice"),
    ("rates", "wider", "another grid"), ("report", "dry", "another profile"), ("report", "wider", "another grid")])
def test_runs_that_do_not_pool_are_refused_in_one_line_and_nothing_is_written(runs, tmp_path, command, other, why):
    extra = {"fit": ["--plot", tmp_path / "figs.png"], "rates": [], "report": ["-o", tmp_path / "r.html"]}[command]
    res = invoke(command, runs["day1"], runs[other], *extra)
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and why in res.stderr, res.output
    assert res.stdout == "" and tree(tmp_path) == []
    res = invoke(command, runs["day1"], runs["day2"], "--by", "rig" if command != "fit" else "day", *extra)
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and tree(tmp_path) == []


def test_two_halves_of_one_planted_data_set_pooled_recover_the_truth_as_the_whole_does(tmp_path) -> None:
    truth = PlantedBand(x_mm=(40, 50, 60, 70, 80), repeats=4)
    df = make_band_trials(11, truth)
    grid = {"x": [40.0, 80.0, 10.0], "z": [116.0, 135.0, 1.0], "theta": [0.0, 12.0, 1.0], "repeats": 4}
    whole = write_run(tmp_path / "whole", df, grid=grid)
    halves = [write_run(tmp_path / name, df[df.trial_index % 2 == parity].reset_index(drop=True), grid=grid)
              for name, parity in (("odd", 1), ("even", 0))]
    for method in ("threshold", "band"):
        args = ("--method", method, "--n-boot", "200", "--json")
        fits = {}
        for name, runs in (("whole", [whole]), ("pooled", halves), ("half", halves[:1])):
            res = invoke("fit", *runs, *args)
            assert res.exit_code == 0, res.output
            fits[name] = json.loads(res.stdout)["law"]
        w, p, h = fits["whole"], fits["pooled"], fits["half"]
        lo, hi = p["slope_ci95"]
        if method == "band":  # the threshold rule's estimand is its own line, not the planted centre
            assert lo < truth.slope_deg_per_mm < hi, p
            t_lo, t_hi = p["theta_mid_ci95"]
            assert t_lo < truth.slope_deg_per_mm * 125.5 + truth.intercept_deg < t_hi, p
        # The pool is the whole data set again: the same law and intervals, narrower than a half's.
        for key in ("slope_deg_per_mm", "theta_mid_deg"):
            assert p[key] == pytest.approx(w[key], abs=1e-9)
        assert p["slope_ci95"] == pytest.approx(w["slope_ci95"], abs=1e-9)
        assert hi - lo < h["slope_ci95"][1] - h["slope_ci95"][0]


def test_the_readme_quotes_the_pooled_line_its_tour_prints(tmp_path) -> None:
    grid = ["--x", "50:70:10", "--z", "120:130:1", "--theta", "0:12:2", "--repeats", "3", "--no-progress"]
    assert invoke("sweep", *grid, "--order", "serpentine", "--out", tmp_path / "b").exit_code == 0
    assert invoke("sweep", *grid, "--seed", "2", "--out", tmp_path / "b2").exit_code == 0
    line = invoke("fit", tmp_path / "b", tmp_path / "b2", "--n-boot", "0").stdout.splitlines()[0]
    readme = " ".join(docs_text().split())
    assert f"`{line}`".replace("pooled   ", "pooled ") in readme.replace("pooled   ", "pooled "), line
