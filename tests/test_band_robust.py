"""The robust band model, its checks and the honest threshold intervals, on planted truths.

The truths come from tests/planted.py, which draws trials event by event (chance success,
lapse, on-band success) and never calls the fitter's model code.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.checks import check_band
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.analysis.methods import fit_report
from flexflip_cli.analysis.threshold import threshold_fit
from flexflip_cli.errors import InputError
from tests.planted import PAPER_X, Truth, draw_truth


def _paper_truth(**kw) -> Truth:
    peak = tuple(0.95 * math.exp(-2.5 * ((x - 60) / 30) ** 2) for x in PAPER_X)
    width = tuple(1.8 * math.exp(-1.2 * ((x - 60) / 30) ** 2) for x in PAPER_X)
    return Truth(-0.9, 120.5, peak, width, **kw)


def test_chance_successes_off_the_band_leave_the_line_where_it_is() -> None:
    truth = _paper_truth(floor=0.05, lapse=0.03)
    df = truth.trials(np.random.default_rng(11))
    fit = band_fit(df, n_draws=200, seed=1)
    law = fit.law
    assert fit.floor_identified
    assert fit.model.floor == pytest.approx(0.05, abs=0.01)
    assert law.slope_ci95[0] <= -0.9 <= law.slope_ci95[1]
    assert law.intercept_ci95[0] <= 120.5 <= law.intercept_ci95[1]
    assert law.slope_deg_per_mm == pytest.approx(-0.9, abs=0.03)  # tells −0.90 from −0.95
    # The peak carries the lapses: at x = 60 it is the floor plus (1 − floor)(1 − lapse)·0.95.
    assert float(fit.model.peak(60.0)[0]) == pytest.approx(0.05 + 0.95 * 0.97 * 0.95, abs=0.06)
    assert float(fit.model.peak(60.0)[0]) < 0.97
    doc = fit.to_json()
    assert doc["model"]["floor"] == pytest.approx(fit.model.floor)
    assert set(doc["model"]["peak_per_x"]) == {f"{x:g}" for x in PAPER_X}
    assert set(doc["model"]["width_deg_per_x"]) == {f"{x:g}" for x in PAPER_X}


def test_without_off_band_trials_the_floor_is_reported_as_not_identified() -> None:
    # Every tested θ sits within one width of the line: no trial says what the floor is.
    truth = replace(_paper_truth(floor=0.05), x_mm=(50.0, 60.0, 70.0),
                    peak_by_x=(0.9, 0.95, 0.9), width_by_x=(2.0, 2.0, 2.0),
                    z_mm=(125.0, 126.0, 127.0, 128.0), theta_deg=(5.0, 5.5, 6.0, 6.5, 7.0))
    fit = band_fit(truth.trials(np.random.default_rng(2)), n_draws=50)
    assert not fit.floor_identified
    doc = fit.to_json()["model"]
    assert doc["floor"] is None and doc["floor_ci95"] is None
    assert "not identified" in doc["floor_note"]
    report = fit_report(truth.trials(np.random.default_rng(2)), "band", n_boot=50)
    assert any("floor" in w and "not identified" in w for w in report.warnings)


def test_the_threshold_interval_holds_its_estimate_and_its_estimand() -> None:
    hits = contains = 0
    for seed in range(6):
        truth = _paper_truth(floor=0.03, lapse=0.02)
        configs = count_configs(truth.trials(np.random.default_rng(100 + seed)))
        fit = threshold_fit(configs, n_boot=300, seed=seed)
        lo, hi = fit.slope_ci95
        contains += lo <= fit.slope_deg_per_mm <= hi
        hits += lo <= truth.rule_line()[0] <= hi
        assert fit.ci_note is None and "band model" in fit.ci_method
    assert contains == 6
    assert hits >= 5


def test_a_lopsided_band_gets_its_threshold_interval_from_the_asymmetric_variant() -> None:
    """The plain band's check rejects a lopsided band; the band model's asymmetric variant describes
    it, so the threshold method's bootstrap draws from that variant and says so."""
    truth = _paper_truth(width_ratio_above=3.0)
    df = truth.trials(np.random.default_rng(5))
    report = fit_report(df, "both", n_boot=100)
    assert report.checks is not None and report.checks.misfit()
    assert report.model.particles.frame.variant == "asymmetric"
    lo, hi = report.threshold.slope_ci95
    assert lo <= report.threshold.slope_deg_per_mm <= hi
    assert "asymmetric variant" in report.threshold.ci_method
    assert any("plain band is rejected" in n for n in report.notes)
    assert not any("lopsided" in w for w in report.warnings)  # the variant fitted has it


def test_a_band_no_variant_describes_gets_no_threshold_interval_and_a_warning() -> None:
    truth = _paper_truth(peak_drop_per_mm=0.08)
    df = truth.trials(np.random.default_rng(5))
    report = fit_report(df, "both", n_boot=100)
    assert report.checks is not None and report.checks.misfit()
    assert math.isnan(report.threshold.slope_ci95[0])
    assert "does not describe" in report.threshold.ci_note
    assert any("peak that changes with z" in w for w in report.warnings)
    doc = report.to_json()
    assert doc["threshold"]["law"]["slope_ci95"] == [None, None]
    assert doc["threshold"]["law"]["ci_note"]


@pytest.mark.parametrize("kw, word", [
    ({"width_ratio_above": 2.5}, "lopsided"),
    ({"curvature": 0.06}, "curved"),
    ({"peak_drop_per_mm": 0.05}, "peak that changes with z"),
])
def test_each_shape_check_names_what_is_wrong(kw: dict, word: str) -> None:
    df = _paper_truth(**kw).trials(np.random.default_rng(9))
    checks = check_band(band_fit(df, n_draws=0))
    assert any(word in w for w in checks.warnings())


def test_shape_checks_stay_quiet_on_data_the_model_describes() -> None:
    alarms = 0
    for seed in range(8):
        df = draw_truth("floor_lapse", np.random.default_rng(seed)).trials(
            np.random.default_rng(50 + seed))
        checks = check_band(band_fit(df, n_draws=0))
        alarms += any(s.p_value < 0.01 for s in checks.shape)
    # Three tests at 1 % each: about 3 % of clean sets warn; 3 of 8 would be far off.
    assert alarms <= 2


def test_calibration_flags_an_x_whose_rates_the_model_misses() -> None:
    truth = _paper_truth()
    df = truth.trials(np.random.default_rng(4))
    # At x = 60, every success in θ ≥ 8 becomes a failure: a hole the band cannot follow.
    hole = (df.x_mm == 60) & (df.theta_deg >= 6) & (df.z_mm <= 122)
    df.loc[hole, ["success", "outcome"]] = [0.0, "failure"]
    checks = check_band(band_fit(df, n_draws=0))
    by_x = {c.x_mm: c.p_value for c in checks.calibration}
    assert by_x[60.0] < 0.01
    assert min(p for x, p in by_x.items() if x != 60.0) > 1e-3


def test_disagreeing_methods_are_warned_about() -> None:
    # The surrogate-like clipped band: threshold flattens the slope beyond its interval.
    truth = replace(_paper_truth(floor=0.02), slope=-1.05, intercept=6.0 + 1.05 * 127.0)
    report = fit_report(truth.trials(np.random.default_rng(3)), "both", n_boot=200)
    thr, band = report.threshold, report.band.law
    disjoint = thr.slope_ci95[1] < band.slope_ci95[0] or band.slope_ci95[1] < thr.slope_ci95[0]
    assert disjoint == any("disagree" in w for w in report.warnings)


@pytest.mark.parametrize("rows, match", [
    ([(60, z, t, 1) for z in (120, 121) for t in range(5)], "successes"),
    ([(60, z, t, 0) for z in (120, 121) for t in range(5)], "failures"),
    ([(60, 120, t, t % 2) for t in range(5)], "single z"),
])
def test_fits_that_cannot_be_made_say_why(rows, match) -> None:
    import pandas as pd

    df = pd.DataFrame(rows, columns=["x_mm", "z_mm", "theta_deg", "success"]).assign(
        outcome=lambda d: np.where(d.success == 1, "success", "failure"))
    with pytest.raises(InputError, match=match):
        band_fit(df, n_draws=0)


@pytest.mark.parametrize("kw, match", [
    ({"threshold": float("nan")}, "threshold"),
    ({"x_fraction": float("nan")}, "x fraction"),
    ({"n_boot": -5}, "n-boot"),
    ({"n_boot": 10**9}, "n-boot"),
])
def test_fit_options_no_fit_can_use_are_refused(kw, match) -> None:
    df = _paper_truth().trials(np.random.default_rng(0))
    with pytest.raises(InputError, match=match):
        fit_report(df, "threshold", **kw)


@pytest.mark.parametrize("body, match", [
    ("x_mm,z_mm,theta_deg,success\n" + "".join(f"60,{z},{t},1\n" for z in (120, 121) for t in range(4)),
     "successes"),
    ("x_mm,z_mm,theta_deg,success\n" + "".join(f"60,{z},{t},0\n" for z in (120, 121) for t in range(4)),
     "failures"),
    ("x_mm,z_mm,theta_deg,success\n60,inf,3,1\n60,121,3,0\n60,122,4,1\n", "infinite"),
    ("x_mm,z_mm,theta_deg,success\n60,120,3,1\n60,120,4,0\n60,120,5,1\n", "z"),
])
def test_fit_refuses_csvs_no_law_can_be_fitted_to(tmp_path, body: str, match: str) -> None:
    from flexflip_cli.analysis.load import load_trials

    path = tmp_path / "t.csv"
    path.write_text(body)
    for method in ("threshold", "band", "both"):
        with pytest.raises(InputError, match=match):
            fit_report(load_trials(path), method, n_boot=10)


def test_the_band_counts_predicted_feasible_cells_over_the_whole_grid_it_spans() -> None:
    # A quarter of the grid tested at random (as an adaptive sweep tests it): the band model's
    # per-x counts are over every grid cell, so they match the full sweep's, not a quarter of it.
    truth = _paper_truth(floor=0.02)
    df = truth.trials(np.random.default_rng(8))
    full = band_fit(df, n_draws=0)
    part = band_fit(df.sample(frac=0.3, random_state=1), n_draws=0)
    full_counts = np.array([c for _, c in full.law.feasible_per_x], float)
    part_counts = np.array([c for _, c in part.law.feasible_per_x], float)
    # Counting only the tested cells would give about 30 % of the full sweep's counts.
    assert 0.75 * full_counts.sum() <= part_counts.sum() <= 1.25 * full_counts.sum()
    assert np.abs(part_counts - full_counts).max() <= 0.25 * full_counts.max()
    assert part.law.n_feasible == int(part_counts.sum())


@pytest.mark.parametrize("seed, trials_per_cell", [(2, 5), (3, 5), (5, 40)])
def test_calibration_p_values_agree_with_a_brute_force_parametric_bootstrap(seed, trials_per_cell) -> None:
    """Each x's calibration p-value against the share of 4000 data sets, drawn at the fitted
    rates by numpy's binomial sampler, whose Pearson X² (written out here) reaches the
    observed one: the scaled χ² the check uses stays within a few hundredths of it."""
    truth = _paper_truth(floor=0.03)
    df = pd.concat([truth.trials(np.random.default_rng(seed * 100 + r)) for r in range(trials_per_cell // 5)])
    fit = band_fit(df, n_draws=0)
    checks = check_band(fit)
    cfg = fit.configs
    p = np.clip(fit.predicted(), 1e-9, 1 - 1e-9)
    edges = np.array([0.0, 0.05, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0 + 1e-9])
    third = np.minimum((3 * (cfg.z_mm - cfg.z_mm.min()) / np.ptp(cfg.z_mm)).astype(int), 2)
    bins = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, 6) + 7 * third
    rng = np.random.default_rng(seed)
    sims = rng.binomial(cfg.n[None, :], p[None, :], size=(4000, p.size))
    for check in checks.calibration:
        at = cfg.x_mm == check.x_mm
        b, n, q = bins[at], cfg.n[at], p[at]

        def x2(k):
            o = np.stack([np.bincount(b, weights=row, minlength=21) for row in np.atleast_2d(k)])
            e = np.bincount(b, weights=n * q, minlength=21)
            v = np.bincount(b, weights=n * q * (1 - q), minlength=21)
            return (((o - e) ** 2)[:, v > 1e-9] / v[v > 1e-9]).sum(axis=1)

        observed = x2(cfg.k[at].astype(float))[0]
        assert observed == pytest.approx(check.statistic, rel=1e-9)
        brute = float(np.mean(x2(sims[:, at].astype(float)) >= observed))
        assert abs(check.p_value - brute) <= 0.04, (check.x_mm, check.p_value, brute)
