"""Adaptive sweeps: planted truths on the mock rig, the journal's batches, resume, bad input.

The planted band below is written here, independently of flexflip_cli.adaptive: its own
functional form (a logistic fall-off of the peak in x, a width with a bump at the best x), its
own slope, intercept and best x (none of them the paper's), and its own x interval computed by
the threshold rule on the grid: by default from the count the full grid expects (each cell the
binomial chance that its repeats pass the threshold), or from the cells whose rate passes it.
"""

from __future__ import annotations

import json
import math
import re
import sqlite3

import numpy as np
import pytest
from helpers import docs_text, flexflip, tree
from scipy.stats import binom

from flexflip_cli import sweeps
from flexflip_cli.adaptive.planner import AdaptiveSettings
from flexflip_cli.backends.base import Judgement
from flexflip_cli.backends.mock import MockJudge
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.runner import build_mock_rig
from flexflip_cli.store import read_batches, read_trials

GRID = GridSpec(AxisRange(40, 80, 10), AxisRange(110, 126, 1), AxisRange(0, 14, 1), 5)
SLOPE, INTERCEPT, FLOOR = -0.7, 89.6, 0.05


class PlantedBand:
    """P(success) of a planted band: floor 0.05, peak ≤ 0.92 falling off above x = 73 mm."""

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = FLOOR + 0.87 / (1.0 + np.exp((x - 73.0) / 5.0))
        width = 1.7 * np.exp(-(((x - 50.0) / 40.0) ** 2))
        d = theta - (SLOPE * z + INTERCEPT)
        return FLOOR + (peak - FLOOR) * np.exp(-0.5 * (d / width) ** 2)

    def decide(self, x_mm, z_mm, theta_deg, rng):
        if rng.random() < float(self.probability(x_mm, z_mm, theta_deg)):
            return Judgement("success", None, {})
        return Judgement("failure", "no_contact", {})


def feasible_count(model, grid, x, threshold=0.6, rule="grid"):
    """Cells at x that count as feasible, by plain loops: under `grid`, the chance that the full
    grid's repeats at a cell show a rate ≥ threshold, summed; under `rates`, the cells with p ≥ threshold."""
    cells = [float(model.probability(x, z, t)) for z in grid.z.values() for t in grid.theta.values()]
    if rule == "rates":
        return sum(p >= threshold for p in cells)
    need = math.ceil(threshold * grid.repeats - 1e-9)  # successes of `repeats` that pass the threshold
    return sum(float(binom.sf(need - 1, grid.repeats, p)) for p in cells)


def planted_interval(model, grid, threshold=0.6, fraction=0.7, rule="grid"):
    """The threshold rule on the planted probabilities of every grid cell, by plain loops."""
    xs = grid.x.values()
    counts = [feasible_count(model, grid, x, threshold, rule) for x in xs]
    best = int(np.argmax(counts))
    lo = hi = best
    while lo > 0 and counts[lo - 1] >= fraction * counts[best]:
        lo -= 1
    while hi < len(xs) - 1 and counts[hi + 1] >= fraction * counts[best]:
        hi += 1
    return [float(xs[lo]), float(xs[hi])]


def run_planted(path, settings, seed=3, model=None, fault_rates=None):
    prof = sweeps.prepare_profile(None, dry_run=True)
    store = sweeps.create_adaptive_run(path, prof, GRID, settings, seed)
    rig = build_mock_rig(prof, seed, fault_rates=fault_rates)
    rig.judge = MockJudge(model or PlantedBand(), rig.clock, seed=seed, judge_s=1.0)
    decisions = []
    result = sweeps.run_stored(store, prof, rig=rig, planner=sweeps.planner_for(store, decisions.append))
    return result, decisions


@pytest.mark.slow
def test_adaptive_sweep_finds_a_planted_band(tmp_path):
    settings = AdaptiveSettings(max_trials=1500, batch=40)
    result, decisions = run_planted(tmp_path / "run", settings)
    assert result.status == "finished"
    final = decisions[-1]
    assert final["stop"] and final["reason"] == "targets met", final["reason"]
    law = final["law"]
    z_mid = 0.5 * (110 + 126)
    assert abs(law["slope_deg_per_mm"] - SLOPE) <= 0.05
    assert abs(law["theta_mid_deg"] - (SLOPE * z_mid + INTERCEPT)) <= 0.5
    # One run is one draw of a 95 % interval (its coverage over many seeds is the benchmark's):
    # here the truth only has to be within twice the half-width, i.e. not grossly overconfident.
    lo, hi = law["slope_ci95"]
    assert lo - (hi - lo) / 2 <= SLOPE <= hi + (hi - lo) / 2, (lo, hi)
    # Every x decided (the stop on verdicts), the ones `in` the planted interval.
    assert law["x_interval_in_mm"] == planted_interval(PlantedBand(), GRID) == [40.0, 60.0]
    assert all(v["verdict"] != "undecided" for v in law["x_verdicts"])
    assert law["slope_half_width"] <= 0.05 and law["theta_half_width"] <= 0.5
    # Far fewer trials than the grid, all of them on grid configurations, numbered by batch.
    df = read_trials(tmp_path / "run")
    assert len(df) == result.done < GRID.n_configs
    configs = {tuple(c) for c in GRID.configs()}
    assert all(tuple(r) in configs for r in df[["x_mm", "z_mm", "theta_deg"]].to_numpy())
    batches = read_batches(tmp_path / "run")
    assert [b["batch"] for b in batches] == list(range(len(batches)))
    sizes = df.groupby("batch").size()
    assert sizes.iloc[0] == settings.first_batch and (sizes.iloc[1:] <= settings.batch).all()
    assert list(sizes) == [b["n_chosen"] for b in batches[:-1]]
    # The design aims at the band's edges: trials concentrate near the planted centre line.
    d = np.abs(df["theta_deg"] - (SLOPE * df["z_mm"] + INTERCEPT))
    assert np.median(d[df["batch"] > 0]) < np.median(np.abs(GRID.configs()[:, 2] - (SLOPE * GRID.configs()[:, 1] + INTERCEPT)))


@pytest.mark.slow
def test_aiming_at_the_law_only_stops_on_the_law_and_recovers_it(tmp_path):
    """--targets slope,theta: the design stops once both half-widths are met, whatever P(x), and the
    law it reports is the planted one."""
    settings = AdaptiveSettings(max_trials=1500, batch=40, targets=("slope", "theta"))
    result, decisions = run_planted(tmp_path / "run", settings, seed=5)
    final = decisions[-1]
    assert result.status == "finished" and final["reason"] == "targets met"
    law = final["law"]
    assert law["slope_half_width"] <= 0.05 and law["theta_half_width"] <= 0.5
    assert abs(law["theta_mid_deg"] - (SLOPE * 118.0 + INTERCEPT)) <= 0.5
    # One run is one draw of a 95 % interval: over three seeds (simulated), at least two hold the
    # planted slope (P ≥ 0.99 for a calibrated interval).
    from flexflip_cli.adaptive.planner import simulate

    held = 0
    for other in (5, 6, 7):
        lo, hi = simulate(GRID, settings, other, PlantedBand()).final.slope_ci95
        held += lo <= SLOPE <= hi
    assert held >= 2
    # The stop did not wait for the x interval: some step before the last had the law's targets unmet.
    assert any(d["law"] and d["law"]["slope_half_width"] > 0.05 for d in decisions[1:-1])
    assert final["targets"]["asked"] == ["slope", "theta"]
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["adaptive"]["targets"] == ["slope", "theta"]


class PlateauBand(PlantedBand):
    """A planted band whose x-shape no quadratic follows: the same peak and width at x = 40, 50 and
    60 mm, then a cliff (peak 0.3 at 70 mm, the floor at 80 mm); every x's feasible count is far
    from the rule's edge (ratio 1 or 0)."""

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = np.interp(x, [40.0, 60.0, 70.0, 80.0], [0.9, 0.9, 0.3, FLOOR])
        d = theta - (SLOPE * z + INTERCEPT)
        return FLOOR + (peak - FLOOR) * np.exp(-0.5 * (d / 1.5) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("seed, rule", [(1, "grid"), (4, "rates")])
def test_a_band_whose_x_shape_is_no_quadratic_gets_the_rules_interval(tmp_path, seed, rule):
    """The design's model is quadratic in x, the planted band is not: the x interval it reports
    is still the threshold rule applied to the planted band (either count), and so is the law."""
    model = PlateauBand()
    truth = planted_interval(model, GRID, rule=rule)
    assert truth == [40.0, 60.0]
    settings = AdaptiveSettings(max_trials=1500, batch=40, x_rule=rule)
    result, decisions = run_planted(tmp_path / "run", settings, seed=seed, model=model)
    law = decisions[-1]["law"]
    assert decisions[-1]["x_rule"] == rule
    assert law["x_interval_in_mm"] == truth, law["x_verdicts"]
    assert abs(law["slope_deg_per_mm"] - SLOPE) <= 0.05
    assert abs(law["theta_mid_deg"] - (SLOPE * 118.0 + INTERCEPT)) <= 0.5
    assert result.done < GRID.n_configs


class GridVersusRatesBand(PlantedBand):
    """A band where the full grid and the rule on the rates disagree, both far from the rule's cut:
    at x = 50 and 70 mm the peak is 0.62 and the band wide, so few cells reach a rate of 0.6 (count
    ratio 0.45) but many pass 3 of 5 trials about two times in three (the count the grid expects: 0.92)."""

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = FLOOR + (0.95 - FLOOR) * np.exp(-(((x - 60.0) / 15.0) ** 2))
        width = 1.0 + 0.6 * ((x - 60.0) / 10.0) ** 2
        d = theta - (SLOPE * z + INTERCEPT)
        return FLOOR + (peak - FLOOR) * np.exp(-0.5 * (d / width) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_the_x_interval_is_the_one_the_full_grid_would_report(tmp_path, seed):
    """By default the design reports the interval of the count a full grid of the same repeats
    expects, and settles it: on this band that is 50–70 mm, where the rule on the rates says 60."""
    model = GridVersusRatesBand()
    truth = planted_interval(model, GRID)
    assert truth == [50.0, 70.0] and planted_interval(model, GRID, rule="rates") == [60.0, 60.0]
    counts = [feasible_count(model, GRID, x) for x in GRID.x.values()]
    assert min(abs(c / max(counts) - 0.7) for c in counts) > 0.15  # far from the cut
    result, decisions = run_planted(tmp_path / "run", AdaptiveSettings(max_trials=1500, batch=40), seed=seed, model=model)
    final = decisions[-1]
    assert final["reason"] == "targets met" and final["x_rule"] == "grid"
    assert final["law"]["x_interval_in_mm"] == truth, final["law"]["x_verdicts"]
    assert all(v["verdict"] != "undecided" for v in final["law"]["x_verdicts"])
    assert abs(final["law"]["slope_deg_per_mm"] - SLOPE) <= 0.05
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["adaptive"]["x_rule"] == "grid"
    # The full grid itself, run on the same band: its threshold fit reports the same interval.
    full = tmp_path / "full"
    prof = sweeps.prepare_profile(None, dry_run=True)
    store = sweeps.create_run(full, prof, GRID, "random", seed)
    rig = build_mock_rig(prof, seed)
    rig.judge = MockJudge(model, rig.clock, seed=seed, judge_s=1.0)
    assert sweeps.run_stored(store, prof, rig=rig).status == "finished"
    fit = json.loads(flexflip("fit", full, "--json").stdout)
    assert fit["x_interval_mm"] == truth, fit["x_interval_mm"]


class EdgeBand(PlantedBand):
    """A planted band whose x = 70 mm sits on the threshold rule's edge: its feasible-cell count
    (the count the full grid expects) is x_fraction × the best x's. The width falls smoothly with
    x, 1.6° · exp(−((x − 50) / L)²), with the fall-off L set here by bisection."""

    def __init__(self, fraction=0.7):
        self.fall_off = 0.0
        xs = GRID.x.values()
        count = lambda x: feasible_count(self, GRID, x)  # noqa: E731
        lo, hi = 10.0, 200.0
        for _ in range(30):
            self.fall_off = 0.5 * (lo + hi)
            lo, hi = (lo, self.fall_off) if count(70.0) / max(count(x) for x in xs) > fraction else (self.fall_off, hi)
        self.ratio = count(70.0) / max(count(x) for x in xs)

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        d = theta - (SLOPE * z + INTERCEPT)
        width = 1.6 * np.exp(-(((x - 50.0) / self.fall_off) ** 2))
        return FLOOR + (0.9 - FLOOR) * np.exp(-0.5 * (d / width) ** 2)


@pytest.mark.slow
def test_an_x_on_the_rules_edge_gets_a_verdict_and_the_design_stops_on_its_targets(tmp_path):
    """One grid x sits on the threshold rule's edge: no finite run decides it, so it is not where
    the budget goes. The design stops on its targets, the edge x called `in`, `out` or `at the cut`
    (each within the tolerance of the truth), the best x `in`; while it was open, the decisions
    named it with its count/best range."""
    model = EdgeBand()
    assert abs(model.ratio - 0.7) < 0.05
    settings = AdaptiveSettings(max_trials=1500, batch=40)
    result, decisions = run_planted(tmp_path / "run", settings, seed=2, model=model)
    final = decisions[-1]
    assert final["reason"] == "targets met" and result.done < settings.max_trials
    verdicts = {v["x_mm"]: v["verdict"] for v in final["law"]["x_verdicts"]}
    assert sorted(verdicts) == [40.0, 50.0, 60.0, 70.0, 80.0]
    assert verdicts[70.0] in ("in", "out", "at the cut") and verdicts[50.0] == "in"
    from flexflip_cli.adaptive.planner import decision_line

    opened = [d for d in decisions if d["law"] and any(v["verdict"] == "undecided" and v["x_mm"] == 70.0
                                                       for v in d["law"]["x_verdicts"])]
    assert opened, "the edge x was never undecided"
    line = decision_line(opened[-1])
    assert "; undecided " in line and "70 mm: P(in) " in line.split("; undecided ", 1)[1]


class OffGridBand(PlantedBand):
    """The planted band's centre line moved 12° above the grid's θ range at every z, or its peak
    lowered below the threshold: no grid cell reaches P = 0.6."""

    def __init__(self, lift_deg=0.0, peak=0.92):
        self.lift, self.peak = lift_deg, peak

    def probability(self, x, z, theta):
        x, z, theta = np.broadcast_arrays(*(np.asarray(v, float) for v in (x, z, theta)))
        d = theta - (SLOPE * z + INTERCEPT + self.lift)
        return FLOOR + (self.peak - FLOOR) * np.exp(-0.5 * (d / 1.5) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("model", [OffGridBand(lift_deg=12.0 + 14.0), OffGridBand(peak=0.4)], ids=["outside", "low-peak"])
def test_a_grid_without_a_feasible_cell_stops_early_and_says_why(tmp_path, model):
    """When no configuration can reach the threshold the design does not spend the budget: two
    posteriors in a row sure of it end the run, the decision says why, and fit refuses in one line."""
    assert max(model.probability(*GRID.configs().T)) < 0.6
    settings = AdaptiveSettings(max_trials=1500, batch=40)
    result, decisions = run_planted(tmp_path / "run", settings, seed=4, model=model)
    final = decisions[-1]
    assert result.status == "finished" and final["stop"]
    assert final["reason"].startswith("no configuration of the grid reaches the threshold"), final["reason"]
    assert final["law"]["x_interval_mm"] is None and final["law"]["p_interval"] >= 0.9
    assert decisions[-2]["law"]["x_interval_mm"] is None and decisions[-2]["law"]["p_interval"] >= 0.9
    assert result.done <= 0.4 * settings.max_trials
    assert len(read_trials(tmp_path / "run")) == result.done


def test_a_planted_band_inside_the_grid_never_stops_as_missing(tmp_path):
    """The same design on the planted band inside the grid: no step is taken for "no band"."""
    from flexflip_cli.adaptive.planner import NO_BAND, simulate

    sim = simulate(GRID, AdaptiveSettings(max_trials=400, batch=40), 3, PlantedBand())
    assert sim.decisions[-1].stop and sim.decisions[-1].reason != NO_BAND
    assert all(d.summary is None or d.summary.x_interval_mm is not None or d.summary.p_interval < 0.9
               for d in sim.decisions[-2:])


def test_the_cli_sweep_of_a_grid_that_misses_the_band_ends_early_and_fit_refuses(tmp_path):
    """README's command: on the mock rig a grid at z 116–117 mm (the surrogate's band lies above
    θ = 12° there) stops after the trials README quotes instead of the 1820-trial budget."""
    quoted = int(re.search(r"there\) stops after (\d+) trials \(zero successes\)", docs_text()).group(1))
    r = flexflip("sweep", "--adaptive", "--out", str(tmp_path / "run"), "--no-progress", "--z", "116:117:1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(tmp_path / "run")  # stdout: the run; the decisions go to stderr
    assert "done (no configuration of the grid reaches the threshold" in r.stderr
    done = len(read_trials(tmp_path / "run"))
    assert done == quoted < 400 and f"finished: {done}/{done} trials" in r.stderr
    fit = flexflip("fit", str(tmp_path / "run"))
    assert fit.returncode == 2 and len(fit.stderr.strip().splitlines()) == 1 and "Traceback" not in fit.stderr
    # plan --adaptive foresees it: the same trials, simulated, and why.
    plan = flexflip("plan", "--adaptive", "--z", "116:117:1")
    assert plan.returncode == 0 and f"adaptive   ≈ {quoted} trials" in plan.stdout
    words = " ".join(plan.stdout.split())  # the summary is wrapped to 80 columns
    assert "no configuration of the grid reaches the threshold" in words and ", x none (P " in plan.stdout
    # status names the design's last decision, for a person and for a script.
    st = flexflip("status", str(tmp_path / "run"))
    assert st.returncode == 0 and "design    batch " in st.stdout
    assert "done (no configuration of the grid reaches the threshold" in st.stdout.split("design    batch ", 1)[1]
    js = json.loads(flexflip("status", str(tmp_path / "run"), "--json").stdout)
    batches = read_batches(tmp_path / "run")
    assert js["adaptive"]["batch"] == batches[-1]["batch"] == len(batches) - 1 and js["adaptive"]["stop"] is True
    assert js["adaptive"]["reason"] == batches[-1]["reason"] and js["adaptive"]["law"]["x_interval_mm"] is None


@pytest.mark.slow
def test_the_budget_stops_the_design_and_faults_never_count(tmp_path):
    settings = AdaptiveSettings(max_trials=200, batch=30, target_slope=0.001)
    clean, d_clean = run_planted(tmp_path / "clean", settings)
    faulty, d_faulty = run_planted(tmp_path / "faulty", settings, fault_rates={"rtde_drop": 0.01, "serial_timeout": 0.01})
    assert clean.status == faulty.status == "finished"
    assert d_clean[-1]["reason"] == "--max-trials 200 reached" and clean.done == 200
    a, b = read_trials(tmp_path / "clean"), read_trials(tmp_path / "faulty")
    attempts = sqlite3.connect(tmp_path / "faulty" / "trials.sqlite").execute(
        "SELECT COUNT(*) FROM attempts WHERE outcome = 'fault'").fetchone()[0]
    assert attempts > 0
    # Retried faults change nothing: the same trials, the same outcomes, the same decisions.
    cols = ["trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome", "batch"]
    assert (b["outcome"] != "fault").all()
    assert a[cols].equals(b[cols])
    strip = lambda ds: [{k: v for k, v in d.items() if k != "choose_s"} for d in ds]  # noqa: E731
    assert strip(d_clean) == strip(d_faulty)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--target-slope", "0"], "--target-slope must be > 0"),
        (["--target-slope", "-0.1"], "--target-slope must be > 0"),
        (["--target-theta", "0"], "--target-theta must be > 0"),
        (["--target-theta", "nan"], "--target-theta must be > 0"),
        (["--max-trials", "50", "--batch", "40"], "smaller than the first batch (80 trials)"),
        (["--batch", "0"], "--batch must be >= 1"),
        (["--order", "serpentine"], "drop --order"),
        (["--order", "random"], "drop --order"),
        (["--z", "120"], "at least two z values"),
        (["--theta", "5:5:1"], "at least two theta values"),
        (["--targets", "slope,intercept"], "--targets takes a comma-separated subset of slope,theta,x"),
        (["--targets", ","], "--targets takes a comma-separated subset"),
        (["--x-rule", "cells"], "--x-rule takes grid or rates, got 'cells'"),
    ],
)
@pytest.mark.parametrize("command", ["sweep", "plan"])
def test_adaptive_bad_input_is_one_line_exit_2_nothing_written(tmp_path, command, args, message):
    argv = [command, "--adaptive", *args] + (["--out", str(tmp_path / "run")] if command == "sweep" else [])
    before = tree(tmp_path)
    r = flexflip(*argv, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = [line for line in r.stderr.splitlines() if line.startswith("flexflip: error")]
    assert len(err) == 1 and message in err[0], r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert tree(tmp_path) == before


@pytest.mark.parametrize("args", [["--target-slope", "0.1"], ["--max-trials", "300"], ["--batch", "10"],
                                  ["--targets", "slope"], ["--x-rule", "rates"]])
def test_adaptive_options_need_adaptive(tmp_path, args):
    r = flexflip("sweep", *args, "--out", tmp_path / "run")
    assert r.returncode == 2 and "needs --adaptive" in r.stderr
    assert not (tmp_path / "run").exists()


def test_resume_of_an_adaptive_run_refuses_new_adaptive_options(tmp_path):
    run = tmp_path / "run"
    r = flexflip("sweep", "--adaptive", "--x", "50:70:10", "--z", "120:130:1", "--theta", "0:12:2",
                 "--batch", "10", "--max-trials", "20", "--out", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["order"] == "adaptive" and manifest["adaptive"]["max_trials"] == 20
    before = (run / "trials.sqlite").read_bytes()
    r = flexflip("sweep", "--resume", run, "--max-trials", "40")
    assert r.returncode == 2 and "--resume takes" in r.stderr
    assert (run / "trials.sqlite").read_bytes() == before


def bench_band():
    """The benchmark's planted band as its docstring states it: θ = −0.6 z + 81.3, best x 70 mm."""
    class Band:
        def probability(self, x, z, theta):
            peak = 0.04 + 0.9 * np.exp(-(((x - 70.0) / 22.0) ** 2))
            width = 1.3 * np.exp(-(((x - 70.0) / 45.0) ** 2))
            return 0.04 + (peak - 0.04) * np.exp(-0.5 * ((theta - (-0.6 * z + 81.3)) / width) ** 2)
    return Band()


def counted_cells(model, grid, threshold=0.6):
    """Cells with P ≥ threshold per grid x, by plain loops."""
    return [sum(model.probability(x, z, t) >= threshold for z in grid.z.values() for t in grid.theta.values())
            for x in grid.x.values()]


@pytest.mark.slow
def test_the_benchmark_command_runs_and_prints_its_table(tmp_path):
    """The README's benchmark command (here with one seed of one scenario) prints the table."""
    import subprocess
    import sys

    from helpers import ROOT

    r = subprocess.run([sys.executable, str(ROOT / "tests" / "benchmarks" / "bench_adaptive.py"), "--seeds", "1",
                        "--scenario", "planted", "--scenario", "random", "--csv", str(tmp_path / "rows.csv")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr
    rows = {line.split()[1] if not line.startswith("planted    full") else "full": line.split()
            for line in r.stdout.splitlines() if line.startswith("planted ")}
    assert set(rows) == {"adaptive", "law-only", "random", "full", "2nd-grid", "grid-band", "grid-fit"}
    assert int(rows["full"][3]) == 9100 and int(rows["2nd-grid"][2]) == 9100
    assert int(rows["adaptive"][2]) == int(rows["random"][2]) < 9100
    assert "truth planted: slope -0.6000" in r.stdout and "goal planted adaptive:" in r.stdout
    assert "goal planted law-only:" in r.stdout and "a second full grid:" in r.stdout
    # The rule on the planted band's own rates (its peak and width at x = 60, 70, 80 mm, counted here).
    assert "rule on the true rates (exact rates): feasible cells per x " \
           f"{[int(c) for c in counted_cells(bench_band(), GridSpec.paper())]}, cut 0.7 × 48 = 33.6, x (60.0, 80.0)" in r.stdout
    # The full grid's most likely interval: the rule on the counts a full grid expects, by loops here.
    most_likely = tuple(planted_interval(bench_band(), GridSpec.paper()))
    assert "the full grid's most likely interval: expected feasible cells per x " in r.stdout
    assert f"x {most_likely}; a full grid's threshold fit reports it " in r.stdout
    import pandas as pd

    df = pd.read_csv(tmp_path / "rows.csv")
    assert set(df["design"]) == {"adaptive", "law-only", "random", "full grid", "2nd-grid", "grid-band", "grid-fit"}
    assert (df["seed"] == 0).all() and set(df["scenario"]) == {"planted", "random"}
    # The planted band is far from the rule's edge: a full grid gives the rule's interval.
    planted = df[df["scenario"] == "planted"]
    assert bool(planted.loc[planted["design"] == "full grid", "x_vs_rule"].iloc[0])
    # The random family's band 0, its rates counted here by plain loops: the margin the table reports.
    assert "random bands: 1 bands" in r.stdout and "x = rule on the exact rates, grid-band:" in r.stdout
    sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))
    from bench_adaptive import RandomBand

    counts = np.array(counted_cells(RandomBand(0), GridSpec.paper()), float)
    margin = np.min(np.abs(counts - 0.7 * counts.max()))
    assert np.allclose(df.loc[df["scenario"] == "random", "rule_margin"], margin)


@pytest.mark.slow
def test_plan_adaptive_predicts_the_mock_sweep_it_simulates(tmp_path):
    """plan --adaptive simulates the design on the profile's outcome model: on the mock rig (no
    faults) the real sweep with the same seed takes exactly the trials and rig time it predicts."""
    grid = ["--x", "40:80:10", "--z", "116:135:1", "--theta", "0:12:1", "--repeats", "5"]
    opts = ["--adaptive", "--batch", "20", "--max-trials", "400", "--seed", "2"]
    r = flexflip("plan", *grid, *opts, "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    plan = json.loads(r.stdout)
    est = plan["adaptive"]
    assert est["outcome_model"] == "surrogate" and 0 < est["n_trials"] <= 400
    assert est["estimated_rig_time_s"] < plan["estimated_rig_time_s"]
    r = flexflip("sweep", *grid, *opts, "--out", tmp_path / "run", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    df = read_trials(tmp_path / "run")
    assert len(df) == est["n_trials"]
    assert df["duration_s"].sum() == pytest.approx(est["estimated_rig_time_s"], rel=0.02)
    final = read_batches(tmp_path / "run")[-1]
    assert final["reason"] == est["reason"] and final["law"] == est["law"]


@pytest.mark.slow
def test_fit_plot_and_report_draw_where_an_adaptive_runs_trials_went(tmp_path):
    """fit --plot and report on an adaptive run add the two adaptive figures; the batch map has a
    panel per tested x whose titles count every trial of the run."""
    import re

    from flexflip_cli.adaptive.figures import figure_trials_by_batch

    run = tmp_path / "run"
    r = flexflip("sweep", "--adaptive", "--x", "50:70:10", "--z", "120:130:1", "--theta", "0:12:2",
                 "--batch", "10", "--max-trials", "40", "--out", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    r = flexflip("fit", run, "--plot", tmp_path / "figs")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    names = {p.name for p in (tmp_path / "figs").iterdir()}
    assert {f"adaptive_{s}.{e}" for s in ("trials_by_batch", "half_widths") for e in ("png", "svg")} <= names
    assert not [n for n in names if ".partial" in n]
    df = read_trials(run)
    fig = figure_trials_by_batch(df, read_batches(run))
    titles = [ax.get_title() for ax in fig.axes if ax.get_title().startswith("x = ")]
    counts = {float(m.group(1)): int(m.group(2)) for m in (re.match(r"x = ([0-9.]+) mm \((\d+) trials\)", t) for t in titles)}
    assert counts == {float(x): int(n) for x, n in df.groupby("x_mm").size().items()}
    assert sum(counts.values()) == len(df) == 40
    r = flexflip("report", run, "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Where the trials went" in html and "half-widths" in html


def test_the_x_rule_is_kept_in_the_manifest_and_older_runs_keep_theirs():
    """A run's settings round-trip through its manifest; a run made before --x-rule (no key) was
    designed on the rates and is resumed on them, so its next batch is the one it would have had."""
    for rule in ("grid", "rates"):
        s = AdaptiveSettings(x_rule=rule, batch=20)
        back = AdaptiveSettings.from_mapping(json.loads(json.dumps(s.to_mapping())))
        assert back.to_mapping() == s.to_mapping() and back.x_rule == rule
    old = {k: v for k, v in AdaptiveSettings().to_mapping().items() if k != "x_rule"}
    assert AdaptiveSettings.from_mapping(old).x_rule == "rates"
    assert AdaptiveSettings().x_rule == "grid"
