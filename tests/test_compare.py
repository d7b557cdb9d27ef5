"""`flexflip compare RUN_A RUN_B`: B − A of the slope and θ̂(mid-z) with 95 % intervals and a
test, the x verdicts side by side; incompatible designs refused in one line. The test's
false-rejection rate over many seeds: tests/benchmarks/bench_compare.py (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers import invoke, tree
from tests.benchmarks.bench_compare import TRUTH, with_slope
from tests.synthetic import make_band_trials, write_run

GRID = {"x": [50.0, 70.0, 10.0], "z": [116.0, 135.0, 1.0], "theta": [0.0, 12.0, 1.0], "repeats": 3}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("compare")
    made = {"same_a": (0, TRUTH), "same_b": (1, TRUTH), "steeper": (3, with_slope(TRUTH, 0.15))}
    out = {name: write_run(root / name, make_band_trials(seed, truth), grid=GRID) for name, (seed, truth) in made.items()}
    narrow = make_band_trials(5, TRUTH)
    narrow = narrow[narrow.z_mm <= 130].reset_index(drop=True)
    out["narrow"] = write_run(root / "narrow", narrow, grid={**GRID, "z": [116.0, 130.0, 1.0]})
    out["csv"] = root / "b.csv"
    make_band_trials(1, TRUTH).to_csv(out["csv"], index=False)
    return out


def _compare(*args) -> dict:
    res = invoke("compare", *args, "--n-boot", "400", "--json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_two_runs_of_one_truth_differ_by_nothing_the_test_can_see(runs) -> None:
    doc = _compare(runs["same_a"], runs["same_b"])
    assert doc["method"] == "band" and doc["z_ref_mm"] == 125.5
    for key in ("slope", "theta_ref"):
        d = doc[key]
        assert d["difference"] == pytest.approx(d["b"] - d["a"])
        lo, hi = d["difference_ci95"]
        assert lo < 0 < hi and d["p_value"] > 0.05, d
    assert doc["x_verdicts_differ_mm"] == []
    assert [v["x_mm"] for v in doc["a"]["x_verdicts"]] == [50.0, 60.0, 70.0]
    # A CSV of the same design compares too (its design from its trials): the same numbers.
    again = _compare(runs["same_a"], runs["csv"])
    assert again["slope"]["difference"] == pytest.approx(doc["slope"]["difference"], abs=1e-9)
    assert any("different sources" in n for n in again["notes"])


def test_a_planted_difference_of_slope_is_found(runs) -> None:
    doc = _compare(runs["same_a"], runs["steeper"])
    d = doc["slope"]
    assert d["p_value"] < 0.001 and d["difference_ci95"][0] < 0.15 < d["difference_ci95"][1], d
    assert doc["slope"]["b"] == pytest.approx(TRUTH.slope_deg_per_mm + 0.15, abs=0.05)
    thr = _compare(runs["same_a"], runs["steeper"], "--method", "threshold")
    assert thr["method"] == "threshold" and thr["slope"]["p_value"] < 0.01


def test_the_text_shows_both_laws_the_differences_and_the_verdicts(runs) -> None:
    res = invoke("compare", runs["same_a"], runs["steeper"], "--n-boot", "200", env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith(f"A        {runs['same_a']} (") and lines[1].startswith(f"B        {runs['steeper']} (")
    assert lines[3].startswith("slope    A -0.") and "differs at 5 %" in lines[4]
    assert lines[5].startswith("θ̂(125.5) A ")
    assert any(line.split()[:1] == ["60"] for line in lines)
    assert max(len(line.replace(str(runs["same_a"].parent), "runs")) for line in lines) <= 80


@pytest.mark.parametrize(("other", "why"), [("narrow", "another z grid"), ("same_a", "given twice")])
def test_runs_of_other_designs_are_refused_in_one_line(runs, other, why) -> None:
    before = tree(runs["same_a"])
    res = invoke("compare", runs["same_a"], runs[other])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and why in res.stderr and res.stdout == "", res.output
    assert tree(runs["same_a"]) == before


@pytest.mark.parametrize("args", [["--method", "both"], ["--n-boot", "0"], ["--seed", "-1"]])
def test_bad_options_are_refused_in_one_line(runs, args) -> None:
    res = invoke("compare", runs["same_a"], runs["same_b"], *args)
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and res.stdout == "", res.output
