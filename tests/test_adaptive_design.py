"""The adaptive design's parts against independent references: the x-interval rule by loops (on
the rates, and on the count the full grid expects), mutual information by its definition, the
posterior on data drawn from a planted band."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import special
from scipy.stats import binom

from flexflip_cli.adaptive.design import (
    Candidates, feasible_counts, greedy_batch, mutual_information, serpentine, space_filling, x_intervals,
)
from flexflip_cli.model.band import Frame, Observations, fit_posterior, weighted_quantile

XS, ZS, TS = np.arange(30.0, 91.0, 10.0), np.arange(116.0, 136.0, 1.0), np.arange(0.0, 13.0, 1.0)
CAND = Candidates.from_axes(XS, ZS, TS)


def interval_by_loops(p_row, nx, threshold, fraction, repeats=None):
    cells = p_row.reshape(nx, -1)
    if repeats is None:
        counts = [int(np.sum(cells[i] >= threshold)) for i in range(nx)]
    else:  # each cell: P(at least threshold · repeats successes of repeats), summed per x
        need = int(np.ceil(threshold * repeats - 1e-9))
        counts = [sum(float(binom.sf(need - 1, repeats, q)) for q in cells[i]) for i in range(nx)]
    if not np.any(p_row >= threshold):
        return -1, -1
    best = counts.index(max(counts))
    lo = hi = best
    while lo > 0 and counts[lo - 1] >= fraction * counts[best]:
        lo -= 1
    while hi < nx - 1 and counts[hi + 1] >= fraction * counts[best]:
        hi += 1
    return lo, hi


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.05, 0.95), st.floats(0.1, 1.0))
def test_x_intervals_follow_the_threshold_rule(seed, threshold, fraction):
    cand = Candidates.from_axes(np.arange(5.0), np.arange(3.0), np.arange(4.0))
    rng = np.random.default_rng(seed)
    p = rng.random((8, len(cand))) ** rng.uniform(0.3, 3.0)
    lo, hi = x_intervals(p, cand, threshold, fraction)
    for m in range(p.shape[0]):
        assert (lo[m], hi[m]) == interval_by_loops(p[m], 5, threshold, fraction)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.05, 0.95), st.floats(0.1, 1.0), st.integers(1, 12))
def test_x_intervals_on_the_count_the_full_grid_expects(seed, threshold, fraction, repeats):
    """The `grid` x rule: each cell counts as the binomial chance that `repeats` trials show a rate
    ≥ threshold; the interval is the threshold rule on those expected counts."""
    cand = Candidates.from_axes(np.arange(5.0), np.arange(3.0), np.arange(4.0))
    rng = np.random.default_rng(seed)
    p = rng.random((8, len(cand))) ** rng.uniform(0.3, 3.0)
    lo, hi = x_intervals(p, cand, threshold, fraction, repeats)
    for m in range(p.shape[0]):
        ref = interval_by_loops(p[m], 5, threshold, fraction, repeats)
        if (lo[m], hi[m]) != ref:  # only a count within rounding of the cut may differ
            counts = feasible_counts(p[m:m + 1], cand, threshold, repeats)[0]
            assert np.min(np.abs(counts - fraction * counts.max())) < 1e-9, (lo[m], hi[m], ref)


def test_the_expected_count_is_the_full_grids_mean_count():
    """Over many simulated full grids (binomial draws of `repeats` trials per cell, rate ≥ threshold
    counted), the mean feasible count per x is the `grid` rule's count."""
    rng = np.random.default_rng(7)
    cand = Candidates.from_axes(np.arange(4.0), np.arange(5.0), np.arange(6.0), repeats=5)
    p = rng.uniform(0.0, 1.0, (1, len(cand)))
    draws = rng.binomial(5, p[0], size=(20000, len(cand))) / 5 >= 0.6
    mean = draws.reshape(20000, 4, -1).sum(axis=2).mean(axis=0)
    assert np.allclose(feasible_counts(p, cand, 0.6, 5)[0], mean, atol=0.06)


def entropy(q):
    return -(q * np.log(q) + (1 - q) * np.log(1 - q))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_mutual_information_is_the_definition_and_bounded(seed):
    rng = np.random.default_rng(seed)
    m, n, k = 30, 6, 3
    p = rng.uniform(0.01, 0.99, (m, n))
    w = rng.random(m)
    w /= w.sum()
    label = rng.integers(0, k, m)
    # I(y; T) = Σ_t Σ_y P(t) P(y|t) log(P(y|t) / P(y)), summed by loops.
    ref = np.zeros(n)
    for j in range(n):
        py1 = float(w @ p[:, j])
        for t in range(k):
            pt = w[label == t].sum()
            if pt == 0:
                continue
            py1_t = float(w[label == t] @ p[label == t, j]) / pt
            for a, b in ((py1_t, py1), (1 - py1_t, 1 - py1)):
                ref[j] += pt * a * np.log(a / b)
    got = mutual_information(p, w, label)
    assert np.allclose(got, ref, atol=1e-9)
    assert np.all(got >= -1e-12) and np.all(got <= entropy(w @ p) + 1e-12)
    # A target every particle agrees on carries no information.
    assert np.allclose(mutual_information(p, w, np.zeros(m, dtype=int)), 0.0, atol=1e-12)


def test_batches_stay_on_the_grid_spread_out_and_run_serpentine():
    rng = np.random.default_rng(0)
    first = space_filling(CAND, 70, rng)
    assert len(first) == 70 and {CAND.index[i, 0] for i in first} == set(range(XS.size))
    scores = np.zeros(len(CAND))
    scores[100] = 1.0
    scores[101] = 0.99  # a neighbour of the best: damped after the best is picked
    scores[1500] = 0.7
    picks = greedy_batch(scores, CAND, 3)
    assert picks[:2] == [100, 1500]
    ordered = serpentine(first, CAND)
    assert sorted(ordered) == sorted(first)
    assert list(CAND.index[ordered, 0]) == sorted(CAND.index[ordered, 0])


def test_a_pick_damps_its_own_x_only():
    """The same (z, θ) at another x measures another x's peak and width: not a near-duplicate."""
    def at(ix, iz, it):
        return int((ix * ZS.size + iz) * TS.size + it)

    scores = np.zeros(len(CAND))
    scores[at(3, 5, 5)] = 1.0
    scores[at(3, 5, 6)] = 0.95   # a θ neighbour at the same x: damped to 0.95 · (1 − 0.6 e^−½) ≈ 0.60
    scores[at(4, 5, 5)] = 0.9    # the same cell one x over: untouched
    scores[at(2, 9, 9)] = 0.7
    picks = greedy_batch(scores, CAND, 3)
    assert picks == [at(3, 5, 5), at(4, 5, 5), at(2, 9, 9)]
    # Picked again, a cell keeps 40 % of its score each time.
    only = np.zeros(len(CAND))
    only[at(0, 0, 0)] = 1.0
    only[at(6, 19, 12)] = 0.3
    assert greedy_batch(only, CAND, 3) == [at(0, 0, 0), at(0, 0, 0), at(6, 19, 12)]


def test_posterior_covers_a_planted_band():
    """Data drawn from a band of the model's own form, with floor and lapses: the 95 % intervals
    of the slope and of θ̂ at mid-z contain the planted values, and the floor is found."""
    a, b, floor = -0.8, 108.0, 0.08
    frame = Frame.from_axes(XS, ZS, TS)
    rng = np.random.default_rng(42)
    c = CAND.configs[rng.integers(0, len(CAND), 2500)]
    u = (c[:, 0] - 60.0) / 30.0
    peak = special.expit(2.0 - 1.5 * u ** 2)
    width = np.exp(np.log(1.6) - 0.4 * u ** 2)
    p = floor + (peak - floor) * np.exp(-0.5 * ((c[:, 2] - a * c[:, 1] - b) / width) ** 2)
    y = (rng.random(len(c)) < p).astype(float)
    post = fit_posterior(frame, Observations.from_trials(c[:, 0], c[:, 1], c[:, 2], y), np.random.default_rng(1))
    slope_lo, slope_hi = weighted_quantile(post.beta[:, 0], post.weight, np.array([0.025, 0.975]))
    mid_lo, mid_hi = weighted_quantile(post.beta[:, 1], post.weight, np.array([0.025, 0.975]))
    assert slope_lo <= a <= slope_hi and slope_hi - slope_lo < 0.2
    theta_mid = a * frame.z_mid_mm + b
    assert mid_lo <= theta_mid <= mid_hi
    gamma = 0.5 * special.expit(post.beta[:, 2])
    assert abs(float(post.weight @ gamma) - floor) < 0.03
    assert post.ess > 100


def band_by_hand(beta, x, z, theta):
    """P(success) of the design's model written out from its definition, one configuration at a time."""
    u = (x - 60.0) / 30.0
    floor = 0.5 * special.expit(beta[2])
    peak = special.expit(beta[3] + beta[4] * u + beta[5] * u * u)
    width = np.exp(beta[6] + beta[7] * u + beta[8] * u * u)
    kappa = 2.0 * np.exp(beta[9])
    r = theta - beta[0] * (z - 125.5) - beta[1]
    return floor + (peak - floor) * np.exp(-0.5 * np.abs(r / width) ** kappa)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_objective_is_the_model_and_its_gradient_is_exact(seed):
    """The negative log posterior and its gradient at random parameters: P against the model written
    out by hand, the gradient against central finite differences (every parameter, the band's shape κ too)."""
    from flexflip_cli.model.band import _Objective

    rng = np.random.default_rng(seed)
    frame = Frame.from_axes(XS, ZS, TS)
    c = CAND.configs[rng.integers(0, len(CAND), 200)]
    obs = Observations.from_trials(c[:, 0], c[:, 1], c[:, 2], (rng.random(200) < 0.3).astype(float))
    obj = _Objective(frame, obs)
    mean, sd = frame.prior()
    beta = mean + 0.5 * sd * rng.standard_normal(mean.size)
    beta[1] = rng.uniform(2.0, 10.0)  # the band inside the θ range, where P varies
    p, _ = obj.parts(beta)
    assert np.allclose(p, band_by_hand(beta, obs.x_mm, obs.z_mm, obs.theta_deg), rtol=1e-9, atol=1e-12)
    _, grad = obj(beta)
    h = 1e-6 * np.maximum(1.0, np.abs(beta))
    numeric = np.array([(obj(beta + h[i] * np.eye(beta.size)[i])[0] - obj(beta - h[i] * np.eye(beta.size)[i])[0]) / (2 * h[i])
                        for i in range(beta.size)])
    assert np.allclose(grad, numeric, rtol=1e-4, atol=1e-4 * max(1.0, float(np.abs(numeric).max())))


def test_posterior_finds_a_flat_topped_band():
    """Data drawn from a band flat across θ (exp(−½|r/w|⁴)): the posterior's shape κ is well above
    the Gaussian's 2 and covers 4, and the slope is still covered."""
    a, b = -0.8, 108.0
    frame = Frame.from_axes(XS, ZS, TS)
    rng = np.random.default_rng(7)
    c = CAND.configs[rng.integers(0, len(CAND), 4000)]
    u = (c[:, 0] - 60.0) / 30.0
    peak = special.expit(2.0 - 1.5 * u ** 2)
    p = 0.03 + (peak - 0.03) * np.exp(-0.5 * np.abs((c[:, 2] - a * c[:, 1] - b) / 1.8) ** 4)
    y = (rng.random(len(c)) < p).astype(float)
    post = fit_posterior(frame, Observations.from_trials(c[:, 0], c[:, 1], c[:, 2], y), np.random.default_rng(1))
    kappa_lo, kappa_hi = weighted_quantile(2.0 * np.exp(post.beta[:, -1]), post.weight, np.array([0.025, 0.975]))
    assert 2.5 < kappa_lo <= 4.0 <= kappa_hi, (kappa_lo, kappa_hi)
    slope_lo, slope_hi = weighted_quantile(post.beta[:, 0], post.weight, np.array([0.025, 0.975]))
    assert slope_lo <= a <= slope_hi


@pytest.mark.slow
def test_the_posteriors_law_intervals_cover_planted_bands_as_often_as_they_claim():
    """80 data sets, each from a band drawn here (slope −1.2…0.3, θ̂ 4–8° at mid-z, width 0.8–2°,
    a Gaussian peak anywhere in x, a floor up to 0.08, half of them flat-topped: none of them the
    model's own x-shape), 1500 trials at random grid configurations: the 95 % intervals of the slope
    and of θ̂ at mid-z hold the planted values in at least 85 % of the sets (nominal 95 %; 68 or
    fewer of 80 has probability 0.2 % if they are right)."""
    frame = Frame.from_axes(XS, ZS, TS)
    held = np.zeros(2, int)
    for k in range(80):
        rng = np.random.default_rng([555, k])
        a, mid, width = rng.uniform(-1.2, 0.3), rng.uniform(4.0, 8.0), rng.uniform(0.8, 2.0)
        best_x, fall_off, peak_max, floor = rng.uniform(30, 90), rng.uniform(20, 40), rng.uniform(0.75, 0.95), rng.uniform(0, 0.08)
        power = rng.choice([2.0, 4.0])
        c = CAND.configs[rng.integers(0, len(CAND), 1500)]
        peak = floor + (peak_max - floor) * np.exp(-(((c[:, 0] - best_x) / fall_off) ** 2))
        r = c[:, 2] - (a * (c[:, 1] - frame.z_mid_mm) + mid)
        y = (rng.random(len(c)) < floor + (peak - floor) * np.exp(-0.5 * np.abs(r / width) ** power)).astype(float)
        post = fit_posterior(frame, Observations.from_trials(c[:, 0], c[:, 1], c[:, 2], y), np.random.default_rng(k))
        for j, truth in enumerate((a, mid)):
            lo, hi = weighted_quantile(post.beta[:, j], post.weight, np.array([0.025, 0.975]))
            held[j] += lo <= truth <= hi
    assert held.min() >= 68, held
