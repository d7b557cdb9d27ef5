import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexflip_cli.analysis.intervals import config_rates, wilson_interval, wilson_intervals
from flexflip_cli.analysis.law import count_configs, recommended_configs
from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.analysis.threshold import apply_rule, threshold_fit
from flexflip_cli.errors import InputError
from tests.synthetic import make_band_trials


def _trials(rows: list[tuple[float, float, float, int, int]]) -> pd.DataFrame:
    """Rows of (x, z, θ, successes, trials) expanded into a trials table."""
    out = []
    for x, z, t, k, n in rows:
        for i in range(n):
            ok = i < k
            out.append({"x_mm": x, "z_mm": z, "theta_deg": t, "success": float(ok),
                        "outcome": "success" if ok else "failure"})
    return pd.DataFrame(out)


def test_wilson_matches_the_closed_form_on_a_paper_table_row() -> None:
    k, n, z = 56, 65, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo, hi = wilson_interval(k, n)
    assert (lo, hi) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (75.7, 92.5)


@given(st.integers(1, 400).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
@settings(max_examples=60, deadline=None)
def test_wilson_brackets_the_observed_rate(kn: tuple[int, int]) -> None:
    k, n = kn
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert hi - lo > 0


@given(st.lists(st.integers(1, 2000).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))), min_size=1, max_size=40))
@settings(max_examples=60, deadline=None)
def test_wilson_intervals_are_scipys_binomtest_wilson_interval_element_by_element(kn: list[tuple[int, int]]) -> None:
    from scipy import stats

    k, n = (np.array(v) for v in zip(*kn))
    lo, hi = wilson_intervals(k, n)
    for i, (ki, ni) in enumerate(kn):
        ci = stats.binomtest(ki, ni).proportion_ci(confidence_level=0.95, method="wilson")
        assert (lo[i], hi[i]) == pytest.approx((ci.low, ci.high), abs=1e-14)
    assert np.isnan(wilson_intervals(np.array([0]), np.array([0]))).all()


def test_config_rates_ignore_faults_and_excluded() -> None:
    df = _trials([(50, 120, 3, 3, 5), (50, 121, 3, 0, 2)])
    extra = pd.DataFrame([{"x_mm": 50, "z_mm": 120, "theta_deg": 3, "success": np.nan,
                           "outcome": "fault"},
                          {"x_mm": 50, "z_mm": 120, "theta_deg": 3, "success": 1.0,
                           "outcome": "excluded"}])
    table = config_rates(pd.concat([df, extra], ignore_index=True))
    first = table.iloc[0]
    assert (first["trials"], first["successes"]) == (5, 3)
    assert first["rate"] == pytest.approx(0.6)
    assert first["wilson_low"] < 0.6 < first["wilson_high"]
    assert table.iloc[1]["successes"] == 0


def test_x_interval_rule_on_known_counts() -> None:
    lo, hi = x_interval_from_counts(np.array([1, 5, 9, 10, 8, 3, 9]), 0.8)
    assert (int(lo), int(hi)) == (2, 4)
    lo, hi = x_interval_from_counts(np.zeros(4), 0.8)
    assert (int(lo), int(hi)) == (-1, -1)


@given(st.lists(st.integers(0, 30), min_size=1, max_size=12), st.floats(0.1, 1.0))
@settings(max_examples=100, deadline=None)
def test_x_interval_is_the_contiguous_run_around_the_best(counts: list[int], frac: float) -> None:
    c = np.array(counts, dtype=float)
    lo, hi = (int(v) for v in x_interval_from_counts(c, frac))
    if c.max() == 0:
        assert lo == hi == -1
        return
    best = int(np.argmax(c))
    assert lo <= best <= hi
    assert np.all(c[lo:hi + 1] >= frac * c.max())
    assert lo == 0 or c[lo - 1] < frac * c.max()
    assert hi == c.size - 1 or c[hi + 1] < frac * c.max()


@given(st.floats(-2.0, 2.0).filter(lambda a: abs(a) > 0.05), st.floats(-50.0, 50.0))
@settings(max_examples=40, deadline=None)
def test_threshold_fit_recovers_a_noiseless_law(slope: float, intercept: float) -> None:
    zs = np.arange(100.0, 110.0)
    rows = []
    for x in (40.0, 50.0, 60.0):
        for z in zs:
            on_law = slope * z + intercept
            rows.append((x, z, on_law, 4 if x == 50.0 else 3, 5))  # feasible
            rows.append((x, z, on_law + 7.0, 1, 5))                 # infeasible
    fit = threshold_fit(_trials(rows), n_boot=0)
    assert fit.slope_deg_per_mm == pytest.approx(slope, abs=1e-9)
    assert fit.intercept_deg == pytest.approx(intercept, abs=1e-6)
    assert fit.r2 == pytest.approx(1.0)
    assert fit.n_feasible == 30 and fit.n_configs == 60
    assert fit.x_interval_mm == (40.0, 60.0)


def test_the_rule_vectorised_matches_least_squares_per_row() -> None:
    rows = [(x, z, 0.5 * z - 50 + dt, 5 if dt == 0 else 0, 5)
            for x in (40.0, 50.0) for z in np.arange(110.0, 120.0) for dt in (0.0, 3.0)]
    configs = count_configs(_trials(rows))
    rng = np.random.default_rng(3)
    feasible = rng.random((20, configs.n.size)) < 0.5
    lines = apply_rule(feasible, configs, 0.8)
    for i, row in enumerate(feasible):
        slope, intercept = np.polyfit(configs.z_mm[row], configs.theta_deg[row], 1)
        assert lines.slope[i] == pytest.approx(slope, abs=1e-9)
        assert lines.intercept[i] == pytest.approx(intercept, abs=1e-7)
    exact = apply_rule(configs.rate >= 0.6, configs, 0.8)
    assert exact.slope[0] == pytest.approx(0.5) and exact.intercept[0] == pytest.approx(-50.0)
    assert (exact.x_low_mm[0], exact.x_high_mm[0]) == (40.0, 50.0)


def test_threshold_fit_json_keys_and_intervals_on_band_data() -> None:
    fit = threshold_fit(make_band_trials(1, fault_fraction=0.05), n_boot=400, seed=2)
    doc = fit.to_json()
    law = doc["law"]
    for key in ("n_trials", "n_configs", "n_feasible", "threshold", "x_interval_mm",
                "feasible_per_x"):
        assert key in doc
    for key in ("slope_deg_per_mm", "intercept_deg", "r2", "slope_ci95", "intercept_ci95"):
        assert key in law
    assert doc["n_trials"] < 9100  # the faults are not counted
    lo, hi = law["slope_ci95"]
    assert lo <= law["slope_deg_per_mm"] <= hi and abs(lo - hi) < 0.2
    assert len(doc["x_interval_mm"]) == 2
    assert sum(doc["feasible_per_x"].values()) == doc["n_feasible"]
    again = threshold_fit(make_band_trials(1, fault_fraction=0.05), n_boot=400, seed=2)
    assert again == fit  # seeded


def test_threshold_fit_refuses_too_few_feasible() -> None:
    with pytest.raises(InputError, match="feasible"):
        threshold_fit(_trials([(50, 120, 3, 1, 5), (50, 121, 3, 4, 5)]), n_boot=0)
    with pytest.raises(InputError, match="threshold"):
        threshold_fit(_trials([(50, 120, 3, 1, 5)]), threshold=1.5)


def test_recommended_configs_follow_the_law_inside_the_interval() -> None:
    fit = threshold_fit(make_band_trials(4), n_boot=0)
    rec = recommended_configs(fit, np.arange(116.0, 136.0))
    assert set(rec["x_mm"]) == {x for x, _ in fit.feasible_per_x
                                if fit.x_interval_mm[0] <= x <= fit.x_interval_mm[1]}
    assert np.allclose(rec["theta_deg"], fit.theta_hat_deg(rec["z_mm"]), atol=0.006)
    assert not math.isnan(rec["theta_deg"].iloc[0])
