"""The fit's vectorised paths against their plain definitions: counts per configuration against
a pandas groupby, the band likelihood's gradient against finite differences, probabilities of
many draws against one draw at a time, the calibration check's moments against enumeration and
simulation, and the simulated and bootstrap draws against the binomial distributions they stand
for."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import stats

from flexflip_cli.analysis.band import EXTENSIONS, fit_band_model
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.analysis.threshold import draw_feasible


def _band_trials(rng: np.random.Generator, xs: np.ndarray, n: int) -> pd.DataFrame:
    x = rng.choice(xs, n)
    z = rng.choice(np.arange(116.0, 136.0), n)
    t = rng.choice(np.arange(0.0, 13.0), n)
    p = 0.03 + 0.9 * np.exp(-0.5 * np.abs((t - (-0.8 * z + 108.0)) / (1.0 + x / 100.0)) ** 2.5)
    return pd.DataFrame({"x_mm": x, "z_mm": z, "theta_deg": t,
                         "success": (rng.random(n) < p).astype(float), "outcome": "success"})


def _assert_counts_are_the_groupbys(got, counted: pd.DataFrame) -> None:
    """count_configs' result against a pandas groupby of the trials it should count."""
    expected = (counted.groupby(["x_mm", "z_mm", "theta_deg"], sort=True)["success"]
                .agg(["size", "sum"]).reset_index())
    np.testing.assert_array_equal(got.x_mm, expected["x_mm"])
    np.testing.assert_array_equal(got.z_mm, expected["z_mm"])
    np.testing.assert_array_equal(got.theta_deg, expected["theta_deg"])
    np.testing.assert_array_equal(got.n, expected["size"])
    np.testing.assert_array_equal(got.k, expected["sum"])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([-0.0, 0.0, 1.5, 2.0, np.nan, 1e9]),
                          st.sampled_from([3.0, -2.25, 7.0]), st.integers(0, 3),
                          st.sampled_from([0.0, 1.0, np.nan]),
                          st.sampled_from(["success", "failure", "fault", "excluded"])),
                min_size=1, max_size=60))
def test_counts_per_configuration_are_a_groupby_of_the_counted_trials(rows) -> None:
    df = pd.DataFrame(rows, columns=["x_mm", "z_mm", "theta_deg", "success", "outcome"])
    counted = df[df["outcome"].isin(["success", "failure"]) & df["success"].isin([0.0, 1.0])
                 & df[["x_mm", "z_mm", "theta_deg"]].notna().all(axis=1)]
    if counted.empty:
        return
    _assert_counts_are_the_groupbys(count_configs(df), counted)


def test_counts_of_scattered_coordinates_match_a_groupby() -> None:
    # Many distinct values on every axis: the product grid would be far larger than the trials.
    rng = np.random.default_rng(4)
    df = pd.DataFrame({"x_mm": rng.normal(60, 10, 3000).round(3), "z_mm": rng.normal(125, 5, 3000).round(3),
                       "theta_deg": rng.normal(6, 3, 3000).round(3),
                       "success": rng.integers(0, 2, 3000).astype(float), "outcome": "success"})
    df = pd.concat([df, df.iloc[:500]], ignore_index=True)  # some configurations twice
    expected = df.groupby(["x_mm", "z_mm", "theta_deg"])["success"].agg(["size", "sum"]).reset_index()
    got = count_configs(df)
    assert got.n.size == len(expected)
    np.testing.assert_array_equal(got.x_mm, expected["x_mm"])
    np.testing.assert_array_equal(got.n, expected["size"])
    np.testing.assert_array_equal(got.k, expected["sum"])


@pytest.mark.parametrize("odd_row", [None, 10, 599_990], ids=["whole grid", "a half-mm x early",
                                                              "a half-mm x late"])
def test_counts_of_many_trials_counted_in_halves_match_a_groupby(odd_row) -> None:
    """Above half a million trials the counts are made in two halves on two threads: they add
    up to a groupby's, also when one half holds a coordinate that is not a whole number (the
    counts then fall back to hashing every value), and with rows left out (missing success)."""
    rng = np.random.default_rng(21)
    rows = 600_000
    df = pd.DataFrame({"x_mm": rng.choice(np.arange(30.0, 91.0, 10.0), rows),
                       "z_mm": rng.choice(np.arange(116.0, 136.0), rows),
                       "theta_deg": rng.choice(np.arange(-3.0, 13.0), rows),
                       "success": rng.integers(0, 2, rows).astype(float), "outcome": "success"})
    df.loc[rng.choice(rows, 50, replace=False), "success"] = np.nan
    if odd_row is not None:
        df.loc[odd_row, "x_mm"] = 45.5
    counted = df[df["success"].notna()]
    _assert_counts_are_the_groupbys(count_configs(df), counted)


@pytest.mark.parametrize("xs", [np.arange(30.0, 91.0, 10.0), np.arange(30.0, 100.0, 5.0)],
                         ids=["per-x basis", "quadratic basis"])
@pytest.mark.parametrize("active", [(), *((e,) for e in EXTENSIONS)], ids=lambda a: "+".join(a) or "base")
def test_band_gradient_and_batched_probabilities(xs, active) -> None:
    configs = count_configs(_band_trials(np.random.default_rng(1), xs, 6000))
    base_design, base_beta, _, _ = fit_band_model(configs)
    # The extended model from the base optimum, as the shape checks fit it.
    design, beta, _, _ = fit_band_model(configs, active=active, start=base_design.unpack(base_beta))
    assert design.basis.kind == ("per_x" if xs.size <= 12 else "poly")
    rng = np.random.default_rng(2)
    for _ in range(3):
        b = beta + rng.normal(scale=0.05, size=beta.size)
        b[2] = 0.04  # a floor inside its bounds
        nll, grad = design.nll_and_grad(b)
        assert nll == pytest.approx(design.nll(b), rel=1e-12)
        h = 1e-6
        numeric = np.array([(design.nll(b + h * e) - design.nll(b - h * e)) / (2 * h)
                            for e in np.eye(b.size)])
        np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-3)
    betas = beta + rng.normal(scale=0.05, size=(7, beta.size))
    many = design.probabilities(betas)
    for row, b in zip(many, betas):
        np.testing.assert_allclose(row, design.probability(b), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("n, p, threshold", [
    (5, 0.5, 0.6), (5, 0.97, 0.6), (5, 1e-4, 0.6), (3, 0.2, 1.0), (10, 0.01, 0.1),
    (550, 0.59, 0.6), (550, 0.45, 0.6), (550, 0.75, 0.6), (7, 0.3, 0.5), (1, 0.3, 0.6),
])
def test_feasibility_draws_follow_the_binomial_tail(n, p, threshold) -> None:
    """The share of draws reaching the threshold is P(k/n ≥ threshold) for k ~ Binomial(n, p),
    within 4.5 standard errors (scipy's binomial tail as the reference)."""
    draws = 200_000
    rng = np.random.default_rng(11)
    feasible = draw_feasible(rng, np.array([n]), np.full((draws, 1), p), threshold)
    k = np.arange(n + 1)
    exact = float(stats.binom.pmf(k, n, p)[k / n >= threshold].sum())
    se = max(np.sqrt(exact * (1 - exact) / draws), 1e-12)
    assert abs(feasible.mean() - exact) <= 4.5 * se


def test_feasibility_draws_per_configuration_match_drawn_binomials() -> None:
    """Mixed trial counts and probabilities in one call: per configuration, the same feasible
    share as thresholding Binomial(n, p) draws, which it replaces."""
    rng = np.random.default_rng(5)
    n = np.array([1, 3, 5, 11, 40, 550, 550, 2000])
    p = np.array([0.6, 0.62, 0.9, 0.55, 0.6, 0.601, 0.2, 0.61])
    reps = 60_000
    fast = draw_feasible(rng, n, np.broadcast_to(p, (reps, n.size)), 0.6).mean(axis=0)
    slow = (rng.binomial(n, p, size=(reps, n.size)) / n >= 0.6).mean(axis=0)
    se = np.sqrt(2 * slow * (1 - slow) / reps) + 1e-9
    assert np.all(np.abs(fast - slow) <= 4.5 * se)


@pytest.mark.parametrize("order", ["C", "F", "columns"])
def test_feasibility_draws_do_not_depend_on_how_the_probabilities_lie_in_memory(order) -> None:
    """The band's draws at the tested configurations are a column selection of its draws over
    the whole grid (Fortran-ordered when taken with an index array): the feasibility draws
    from them are the same as from a C-ordered copy, undecided cells included (each drawn as a
    Binomial(n, p) rate, so near p = threshold about half reach it, not none)."""
    rng = np.random.default_rng(3)
    n = np.full(12, 550)
    p = rng.uniform(0.55, 0.65, size=(400, 12))  # every cell undecided: its rate is drawn
    if order == "F":
        laid_out = np.asfortranarray(p)
    elif order == "columns":
        wide = np.zeros((400, 30))
        at = rng.permutation(30)[:12]
        wide[:, at] = p
        laid_out = wide[:, at]
    else:
        laid_out = p.copy()
    assert np.array_equal(laid_out, p)
    reference = draw_feasible(np.random.default_rng(4), n, p, 0.6)
    feasible = draw_feasible(np.random.default_rng(4), n, laid_out, 0.6)
    assert np.array_equal(feasible, reference)
    exact = 1.0 - stats.binom.cdf(np.ceil(0.6 * 550) - 1, 550, p)
    assert abs(feasible.mean() - exact.mean()) < 0.03


@pytest.mark.parametrize("share", [1.0, 0.3], ids=["full grid", "a third of the grid"])
def test_the_bootstraps_probabilities_are_the_draws_at_the_tested_configurations(share) -> None:
    """band_fit predicts every cell of the spanned grid under each draw; the threshold method's
    bootstrap takes the tested configurations' columns, which must be the model at those."""
    from flexflip_cli.analysis.band import band_fit

    df = _band_trials(np.random.default_rng(3), np.arange(30.0, 91.0, 10.0), 8000)
    if share < 1.0:
        keys = df["x_mm"] * 1e6 + df["z_mm"] * 1e3 + df["theta_deg"]
        chosen = np.random.default_rng(4).permutation(np.unique(keys))[: int(share * keys.nunique())]
        df = df[keys.isin(chosen)]
    fit = band_fit(df, n_draws=50)
    assert fit.draw_probabilities.shape == (50, fit.configs.n.size)
    np.testing.assert_allclose(fit.draw_probabilities, fit.design.probabilities(fit.draws),
                               rtol=1e-13, atol=1e-15)


def _pearson_by_enumeration(n: np.ndarray, p: np.ndarray, bin_of: np.ndarray, n_bins: int):
    """Mean and variance of the calibration X² by summing over every outcome of a few cells."""
    from itertools import product

    from flexflip_cli.analysis.checks import _pearson

    values, probs = [], []
    for ks in product(*(range(int(m) + 1) for m in n)):
        ks = np.array(ks, float)
        obs = np.bincount(bin_of, weights=ks, minlength=n_bins)
        values.append(float(_pearson(obs, n, p, bin_of, n_bins)[0]))
        probs.append(float(np.prod(stats.binom.pmf(ks, n, p))))
    values, probs = np.array(values), np.array(probs)
    mean = float(probs @ values)
    return mean, float(probs @ (values - mean) ** 2)


@pytest.mark.parametrize("n, p, bin_of", [
    ([5, 5, 5], [0.1, 0.5, 0.9], [0, 0, 1]),
    ([3, 4, 2, 5], [0.02, 0.3, 0.97, 0.6], [0, 1, 1, 2]),
    ([1, 1, 6], [0.5, 0.2, 0.999], [1, 1, 1]),
    ([5, 5, 5, 5], [0.8, 0.8, 0.05, 0.4], [0, 1, 2, 3]),
])
def test_calibration_moments_are_the_statistics_exact_ones(n, p, bin_of) -> None:
    """The mean and variance the calibration p-value uses, against the same moments summed over
    every possible outcome of the cells (binomial pmf from scipy)."""
    from flexflip_cli.analysis.checks import _pearson_moments

    n, p, bin_of = np.array(n, float), np.array(p), np.array(bin_of)
    mean, var = _pearson_moments(n, p, bin_of, 4)
    exact_mean, exact_var = _pearson_by_enumeration(n, p, bin_of, 4)
    assert mean == pytest.approx(exact_mean, rel=1e-9)
    assert var == pytest.approx(exact_var, rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 600), st.floats(1e-3, 1 - 1e-3), st.integers(0, 5)),
                min_size=1, max_size=40), st.integers(0, 2**32 - 1))
def test_calibration_moments_match_simulated_counts(cells, seed) -> None:
    """Over many simulated data sets (counts drawn by numpy's binomial sampler, cell by cell),
    the X² statistic's sample mean and variance agree with the exact moments within sampling
    error; the variance's standard error is estimated from the same simulations. Bins whose
    count varies by less than one success are left to simulation by the check (their moments
    hang on outcomes too rare for any sample to show), so every bin here has Var(S) ≥ 1."""
    from flexflip_cli.analysis.checks import _pearson, _pearson_moments

    n = np.array([c[0] for c in cells], float)
    p = np.array([c[1] for c in cells])
    bin_of = np.array([c[2] for c in cells])
    bin_var = np.bincount(bin_of, weights=n * p * (1 - p), minlength=6)
    assume(np.all(bin_var[np.bincount(bin_of, minlength=6) > 0] >= 1.0))
    rng = np.random.default_rng(seed)
    sets = 20_000
    k = rng.binomial(n.astype(int)[None, :], p[None, :], size=(sets, n.size)).astype(float)
    obs = np.stack([np.bincount(bin_of, weights=row, minlength=6) for row in k])
    x2 = _pearson(obs, n, p, bin_of, 6)
    mean, var = _pearson_moments(n, p, bin_of, 6)
    d = x2 - x2.mean()
    se_mean = np.sqrt(x2.var() / sets)
    se_var = np.sqrt(max(np.mean(d ** 4) - x2.var() ** 2, 0.0) / sets)
    assert abs(x2.mean() - mean) <= 5.0 * se_mean + 1e-9
    assert abs(x2.var(ddof=1) - var) <= 5.0 * se_var + 1e-9


@pytest.mark.parametrize("n, p", [(550, 1e-9), (550, 1.0 - 1e-9), (1000, 1e-6), (1000, 1.0 - 1e-6),
                                  (600, 1.6e-6), (5, 0.999), (550, 0.3), (1, 0.5), (3, 2e-4)])
def test_simulated_sets_follow_the_binomial_law(n, p) -> None:
    """The calibration check's simulated counts at one configuration: the share of sets at each
    count is Binomial(n, p)'s within 4.5 standard errors (scipy's pmf as the reference), also
    where they are drawn by a uniform alone (the rarer outcome's chance of happening at all
    below 1e-3, on either side of ½)."""
    from flexflip_cli.analysis.checks import simulated_successes

    sets = 400_000
    k = simulated_successes(np.random.default_rng(8), np.array([n]), np.array([p]), sets)[:, 0]
    assert k.shape == (sets,) and np.all(k == np.round(k)) and k.min() >= 0 and k.max() <= n
    counts = np.bincount(k.astype(int), minlength=n + 1)
    exact = stats.binom.pmf(np.arange(n + 1), n, p)
    se = np.sqrt(exact * (1 - exact) / sets) + 1e-12
    assert np.all(np.abs(counts / sets - exact) <= 4.5 * se + 1.0 / sets)


@pytest.mark.parametrize("n, p", [(20, 0.3), (6, 0.05), (550, 2e-3), (4, 0.9)])
def test_a_count_given_at_least_one_follows_the_conditional_law(n, p) -> None:
    """The inversion that draws a rarely seen count: P(K = k | K ≥ 1) for k ~ Binomial(n, p)."""
    from flexflip_cli.analysis.checks import _count_given_one

    draws = 200_000
    v = np.random.default_rng(9).random(draws)
    pi0 = 1.0 - (1.0 - p) ** n
    k = _count_given_one(np.full(draws, n), np.full(draws, p), v, np.full(draws, pi0))
    exact = stats.binom.pmf(np.arange(n + 1), n, p)
    exact[0] = 0.0
    exact /= pi0
    share = np.bincount(k.astype(int), minlength=n + 1) / draws
    se = np.sqrt(exact * (1 - exact) / draws) + 1e-12
    assert np.all(np.abs(share - exact) <= 4.5 * se + 1.0 / draws)


def test_simulated_sets_mix_drawn_and_uniform_configurations() -> None:
    """Many configurations at once, sparse and dense side by side: each column's mean and
    variance are Binomial(n, p)'s, and columns are independent of one another."""
    from flexflip_cli.analysis.checks import simulated_successes

    n = np.array([550, 550, 40, 1000, 3, 550])
    p = np.array([1e-9, 0.6, 0.5, 1.0 - 1e-7, 0.2, 0.999])
    sets = 100_000
    k = simulated_successes(np.random.default_rng(10), n, p, sets)
    mean, var = n * p, n * p * (1 - p)
    assert np.all(np.abs(k.mean(axis=0) - mean) <= 4.5 * np.sqrt(var / sets) + 1e-9)
    dense = var > 1.0
    corr = np.corrcoef(k[:, dense].T)
    assert np.all(np.abs(corr[~np.eye(corr.shape[0], dtype=bool)]) < 4.5 / np.sqrt(sets))


@pytest.mark.parametrize("n, p", [(5, 0.1), (5, 0.95), (40, 0.3), (40, 0.85)])
def test_feasibility_draws_in_doubt_beside_a_decided_outcome(monkeypatch, n, p) -> None:
    """Where U alone decides the outcome except within _CERTAIN of one end, those few draws are
    compared with π itself: with the margin widened to 5 % (so that they are many) the share
    reaching the threshold is still P(k/n ≥ 0.6) exactly, within 4.5 standard errors."""
    from flexflip_cli.analysis import threshold as thr

    monkeypatch.setattr(thr, "_CERTAIN", 0.05)
    draws = 200_000
    feasible = thr.draw_feasible(np.random.default_rng(12), np.array([n, n]),
                                 np.full((draws, 2), p), 0.6)
    k = np.arange(n + 1)
    exact = float(stats.binom.pmf(k, n, p)[k / n >= 0.6].sum())
    assert min(exact, 1 - exact) < 0.05  # the outcome is one U decides outside the margin
    se = np.sqrt(exact * (1 - exact) / (2 * draws))
    assert abs(feasible.mean() - exact) <= 4.5 * se


def test_the_threshold_method_reports_what_a_fit_with_every_band_interval_reports() -> None:
    """fit --method threshold leaves out the band's intercept and floor profiles and its x end
    points' spread: its output
    (law, intervals, checks, warnings) is the threshold part of `both`, which computes them all;
    the band's slope and θ̂(mid-z) intervals are the same, the others said to be missing."""
    from flexflip_cli.analysis.band import band_fit
    from flexflip_cli.analysis.methods import fit_report

    df = _band_trials(np.random.default_rng(6), np.arange(30.0, 91.0, 10.0), 8000)
    thr = fit_report(df, "threshold", n_boot=200).to_json()
    both = fit_report(df, "both", n_boot=200).to_json()
    assert {k: v for k, v in thr.items() if k not in ("checks", "source")} == both["threshold"]
    assert thr["checks"] == both["checks"]
    part = band_fit(df, n_draws=200, slope_and_mid_only=True).law
    full = band_fit(df, n_draws=200).law
    assert part.slope_ci95 == full.slope_ci95 and part.theta_mid_ci95 == full.theta_mid_ci95
    assert all(np.isfinite(full.intercept_ci95)) and not any(np.isfinite(part.intercept_ci95))
    assert full.ci_note is None and "intercept" in part.ci_note and "x end-point" in part.ci_note
    assert all(np.isfinite(full.x_interval_ci95_mm[0])) and not any(np.isfinite(part.x_interval_ci95_mm[0]))
    assert part.x_interval_mm == full.x_interval_mm


def test_side_by_side_returns_both_results_and_raises_either_error() -> None:
    """The second thread of the fitting code: both results in order, the second computed on
    another thread; an error on either side reaches the caller; a call made from that other
    thread (a fit inside a fit's half) runs both halves there instead of waiting on itself."""
    import threading

    from flexflip_cli.analysis.threads import side_by_side

    names = side_by_side(lambda: threading.current_thread().name, lambda: threading.current_thread().name)
    assert names[0] == threading.current_thread().name and names[1] != names[0]

    def boom():
        raise ValueError("second half failed")

    with pytest.raises(ValueError, match="second half"):
        side_by_side(lambda: 1, boom)
    with pytest.raises(ValueError, match="second half"):
        side_by_side(boom, lambda: 1)
    nested = side_by_side(lambda: 0, lambda: side_by_side(lambda: "a", lambda: "b"))
    assert nested == (0, ("a", "b"))
