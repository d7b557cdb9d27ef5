"""One band model, one answer: the fit and the adaptive design read the same model the same way,
every x gets a verdict, the band's variants are chosen by their checks, and bad options are bad input.

Planted truths come from tests/planted.py (a generator written apart from the model) or are
written here.
"""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from helpers import flexflip, tree
from hypothesis import given, settings
from hypothesis import strategies as st

from flexflip_cli.adaptive.planner import AdaptiveSettings
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.model.band import VARIANTS, Frame, Observations, _Objective, probability
from flexflip_cli.model.fit import Context, model_fit
from flexflip_cli.model.summary import verdict
from tests.planted import PAPER_THETA, PAPER_X, PAPER_Z, draw_truth


def _last_decision(run) -> dict:
    conn = sqlite3.connect(run / "trials.sqlite")
    try:
        return json.loads(conn.execute("SELECT decision FROM batches ORDER BY batch DESC LIMIT 1").fetchone()[0])
    finally:
        conn.close()


@pytest.mark.slow
def test_fit_status_and_the_design_give_one_answer_on_an_adaptive_run(tmp_path):
    run = tmp_path / "ad"
    r = flexflip("sweep", "--adaptive", "--out", run, "--no-progress", "--seed", "3")
    assert r.returncode == 0, r.stderr
    law = _last_decision(run)["law"]
    fit = json.loads(flexflip("fit", run, "--method", "band", "--json").stdout)
    assert fit["law"]["slope_deg_per_mm"] == pytest.approx(law["slope_deg_per_mm"], abs=1e-5)
    assert fit["law"]["slope_ci95"] == pytest.approx(law["slope_ci95"], abs=1e-5)
    assert fit["law"]["theta_mid_ci95"] == pytest.approx(law["theta_mid_ci95"], abs=1e-4)
    assert fit["x_interval_mm"] == law["x_interval_in_mm"]
    assert [v["verdict"] for v in fit["x_verdicts"]] == [v["verdict"] for v in law["x_verdicts"]]
    status = json.loads(flexflip("status", run, "--json").stdout)
    assert status["adaptive"]["law"]["x_interval_in_mm"] == fit["x_interval_mm"]
    # The paper's threshold method counts the tested cells only, and says so in one line.
    thr = flexflip("fit", run)
    assert thr.returncode == 0
    notes = [line for line in thr.stdout.splitlines() if line.startswith("note") and "tested of the grid's" in line]
    assert len(notes) == 1 and "1820" in notes[0]
    both = json.loads(flexflip("fit", run, "--json").stdout)
    assert both["checks"]["band_model_x"]["x_interval_mm"] == fit["x_interval_mm"]


@given(p_in=st.floats(0, 1), below=st.floats(0, 1), above=st.floats(0, 1), target=st.floats(0.55, 0.99))
def test_a_verdict_keeps_the_chance_of_an_error_beyond_the_tolerance_below_its_bound(p_in, below, above, target):
    """below: P(count/best ≥ cut − tolerance); above: P(count/best ≤ cut + tolerance)."""
    v = verdict(p_in, below, above, target)
    assert v in ("in", "out", "at the cut", "undecided")
    strict = 1 - (1 - target) / 2  # a one-sided call holds its error to half the others'
    if v == "in":  # wrong beyond the tolerance means count/best < cut − tolerance
        assert p_in >= target or below >= strict
    if v == "out":
        assert p_in <= 1 - target or above >= strict
    if v == "at the cut":
        assert below >= target and above >= target and 1 - target < p_in < target
    if p_in >= target:
        assert v == "in"
    if v == "undecided":
        assert below < strict and above < strict and not (below >= target and above >= target)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), shape=st.sampled_from(["smooth", "free"]),
       variant=st.sampled_from([v for v in VARIANTS if v != "auto"]))
def test_the_objective_gradient_matches_finite_differences_for_every_variant(seed, shape, variant):
    rng = np.random.default_rng(seed)
    frame = Frame.from_axes(np.array(PAPER_X), np.array(PAPER_Z), np.array(PAPER_THETA), shape, variant)
    n = 150
    obs = Observations.from_trials(rng.choice(PAPER_X, n), rng.choice(PAPER_Z, n), rng.choice(PAPER_THETA, n),
                                   rng.random(n) < 0.4)
    obj = _Objective(frame, obs)
    mean, sd = frame.prior()
    beta = mean + 0.3 * sd * rng.standard_normal(mean.size)
    _, grad = obj(beta)
    h = 1e-6 * np.maximum(1.0, np.abs(beta))
    num = np.array([(obj(beta + e)[0] - obj(beta - e)[0]) / (2 * e[i]) for i, e in enumerate(np.diag(h))])
    assert np.allclose(grad, num, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(num).max()))
    # The particles' vectorised probability is the objective's, row for row.
    p_obj, _ = obj.parts(beta)
    assert np.allclose(probability(beta, frame, obj.powers, obj.zc, obj.theta)[0], p_obj, atol=1e-12)


def _fit(truth, df, **kw):
    axes = tuple(np.asarray(a, float) for a in (truth.x_mm, truth.z_mm, truth.theta_deg))
    return model_fit(count_configs(df), 0.6, 0.7, Context(axes=axes, repeats=truth.repeats, **kw))


@pytest.mark.parametrize("family, variant", [("lopsided", "asymmetric"), ("curved", "curved"), ("clipped", "plain")])
def test_the_band_variant_is_chosen_by_its_check_and_its_intervals_hold_the_centre(family, variant):
    rng = np.random.default_rng([7, len(family)])
    truth = draw_truth(family, rng)
    fit = _fit(truth, truth.trials(rng))
    assert fit.particles.frame.variant == variant
    slope, _ = truth.centre_line()
    lo, hi = fit.law.slope_ci95
    assert lo <= slope <= hi and hi - lo < 0.1
    lo, hi = fit.law.theta_mid_ci95
    assert lo <= truth.centre_mid(fit.law.z_mid_mm) <= hi and hi - lo < 0.5


def test_the_x_shape_follows_the_trials_smooth_on_few_free_on_a_grid_that_rejects_it():
    rng = np.random.default_rng(11)
    truth = draw_truth("x_varying", rng)
    df = truth.trials(rng)
    assert _fit(truth, df).particles.frame.x_shape == "free"
    few = df.iloc[np.sort(rng.choice(len(df), 500, replace=False))]
    assert _fit(truth, few).particles.frame.x_shape == "smooth"


def test_runs_made_before_verdicts_resume_with_their_own_rules():
    old = AdaptiveSettings.from_mapping({"target_slope": 0.05, "x_rule": "grid"})
    assert old.x_tolerance is None and old.x_shape == "smooth"
    new = AdaptiveSettings.from_mapping(AdaptiveSettings().to_mapping())
    assert new.x_tolerance == 0.05 and new.x_shape == "pooled"


@pytest.mark.parametrize("args", [
    ["--method", "band", "--x-shape", "wavy"], ["--shape", "round"], ["--x-tolerance", "1.5"],
    ["--x-tolerance", "nan"], ["--x-rule", "cells"]])
def test_bad_model_options_are_one_line_before_the_run_is_read(tmp_path, args):
    r = flexflip("fit", tmp_path / "no-such-run", *args)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "does not exist" not in r.stderr  # the option is refused first


@pytest.mark.parametrize("args", [["--adaptive", "--x-tolerance", "-0.1"], ["--x-tolerance", "0.1"]])
def test_a_bad_or_misplaced_x_tolerance_writes_nothing(tmp_path, args):
    r = flexflip("sweep", "--out", tmp_path / "run", "--no-progress", *args)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert tree(tmp_path) == []


class _AtTheCut:
    """A planted band (written here) whose x = 80 mm sits exactly on the x rule's cut: its width
    there is scaled until the count a full grid expects is 0.7 × the best x's."""

    def __init__(self, grid) -> None:
        from scipy.optimize import brentq
        from scipy.stats import binom

        self.scale = 1.0

        def ratio(scale: float) -> float:
            self.scale = scale
            p = self.probability(*grid.configs().T)
            counts = binom.sf(2, 5, p).reshape(grid.x.count, -1).sum(axis=1)
            return float(counts[-1] / counts.max())

        self.scale = brentq(lambda s: ratio(s) - 0.7, 0.2, 1.0)

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        width = np.where(x == 80, 1.6 * self.scale, 1.6)
        peak = np.where(x == 40, 0.5, 0.9)
        return 0.03 + (peak - 0.03) * np.exp(-0.5 * ((theta - (-0.7 * z + 89.6)) / width) ** 2)

    def decide(self, x, z, theta, rng):
        from flexflip_cli.backends.base import Judgement

        ok = rng.random() < float(self.probability(x, z, theta))
        return Judgement("success" if ok else "failure", None if ok else "no_contact", {})


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, pytest.param(2, marks=pytest.mark.xfail(
    strict=False, reason="seed 2 stops on its targets at 1320 trials run alone, but reached --max-trials in "
                         "two full-suite runs: an open question of the design's reproducibility"))])
def test_an_x_on_the_cut_does_not_spend_the_budget(seed):
    """No finite run decides an x on the cut; the design stops on its targets instead of running to
    --max-trials, and every x clear of the tolerance gets its true verdict."""
    from flexflip_cli.adaptive.planner import simulate
    from flexflip_cli.grid import AxisRange, GridSpec

    grid = GridSpec(AxisRange(40, 80, 10), AxisRange(110, 126, 1), AxisRange(0, 14, 1), 5)
    band = _AtTheCut(grid)
    sim = simulate(grid, AdaptiveSettings(), seed, band)
    final = sim.decisions[-1]
    assert final.reason == "targets met" and len(sim.trials) < AdaptiveSettings().max_trials
    verdicts = {x: v for x, v, _ in final.summary.x_verdicts}
    assert verdicts[40.0] == "out" and all(verdicts[x] == "in" for x in (50.0, 60.0, 70.0))
    assert verdicts[80.0] in ("in", "out", "at the cut")
