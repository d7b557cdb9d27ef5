"""The paper's threshold fit, with intervals for what it estimates.

The rule: configurations with observed rate ≥ threshold are feasible; θ̂ = a z + b by least
squares of θ on z over them; the x interval is the contiguous run of grid x around the x with
the most feasible cells whose count stays ≥ x_fraction × the best.

What it estimates is the line (and x interval) the same rule gives when every configuration's
*true* rate is known. With five repeats the observed feasible set differs from the true one in a
biased way (cells just below the threshold pass by chance, more of them on the side of the θ
range with more room), so resampling the observed trials measures the estimator's noise around
the wrong centre. The intervals here are instead a parametric bootstrap from the robust band
model (analysis/band.py): draw the band's parameters from their Laplace approximation, compute
the rule's line on those true rates (the estimand of that draw) and on binomial trials drawn from
them (the estimator), and correct the observed estimate by the quantiles of estimator − estimand.
The interval is widened to contain the point estimate itself. When the band model cannot be
fitted, or the model checks reject it, no honest interval can be made and the intervals are
reported as null with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import special

from flexflip_cli.analysis.band import BandFit, band_fit
from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.analysis.intervals import end_frequency, percentile_ci95
from flexflip_cli.analysis.law import (
    NAN_PAIR, ConfigCounts, LawFit, count_configs, grid_fields, mid_z_mm, onehot_x, r2_about_line,
)
from flexflip_cli.analysis.threads import one_blas_thread, side_by_side
from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.errors import InputError

DEFAULT_N_BOOT = 1000


@dataclass(frozen=True)
class RuleLines:
    """The rule's line and x interval for a stack of feasibility sets (NaN where degenerate)."""

    slope: np.ndarray
    intercept: np.ndarray
    x_low_mm: np.ndarray
    x_high_mm: np.ndarray


def apply_rule(feasible: np.ndarray, configs: ConfigCounts, x_fraction: float) -> RuleLines:
    """The paper's rule on (…, n_configs) boolean feasibility, vectorised over leading axes."""
    w = np.atleast_2d(feasible).astype(float)
    # Every sum the rule needs is linear in the feasibility weights: one product with a column
    # per sum (about the configurations' mean, so the moments do not cancel) does a thousand
    # replicates at once. A line needs feasible cells at two distinct z at least.
    z = configs.z_mm - configs.z_mm.mean()
    t = configs.theta_deg - configs.theta_deg.mean()
    z_values, z_index = np.unique(configs.z_mm, return_inverse=True)
    onehot_z = np.zeros((z.size, z_values.size))
    onehot_z[np.arange(z.size), z_index] = 1.0
    columns = np.column_stack([np.ones_like(z), z, t, z * z, z * t, onehot_x(configs), onehot_z])
    sums = w @ columns
    sw, sz, st, szz, szt = sums[:, :5].T
    per_x = sums[:, 5:5 + configs.grid_x_mm.size]
    spans_z = (sums[:, 5 + configs.grid_x_mm.size:] > 0).sum(axis=1) >= 2
    with np.errstate(invalid="ignore", divide="ignore"):
        z_mean, t_mean = sz / sw, st / sw
        var_z = szz - sz * z_mean
        slope = np.where(spans_z & (var_z > 0), (szt - sz * t_mean) / var_z, np.nan)
        intercept = (t_mean + configs.theta_deg.mean()) - slope * (z_mean + configs.z_mm.mean())
    lo, hi = x_interval_from_counts(per_x, x_fraction)
    grid = configs.grid_x_mm
    x_low = np.where(lo >= 0, grid[np.clip(lo, 0, None)], np.nan)
    x_high = np.where(hi >= 0, grid[np.clip(hi, 0, None)], np.nan)
    return RuleLines(slope, intercept, x_low, x_high)


def corrected_interval(estimate: float, estimator: np.ndarray, estimand: np.ndarray,
                       ) -> tuple[float, float]:
    """Basic-bootstrap 95 % interval of the estimand from replicate (estimator, estimand) pairs,
    widened to contain the estimate; NaN if fewer than 90 % of the replicates are defined."""
    err = estimator - estimand
    err = err[np.isfinite(err)]
    if err.size < 0.9 * estimator.size or err.size == 0:
        return NAN_PAIR
    q_lo, q_hi = np.percentile(err, [2.5, 97.5])
    lo, hi = estimate - q_hi, estimate - q_lo
    return float(min(lo, estimate)), float(max(hi, estimate))


_CERTAIN = 1e-12  # below this chance a replicate's outcome at a configuration is decided by U alone


def draw_feasible(rng: np.random.Generator, n: np.ndarray, p: np.ndarray,
                  threshold: float) -> np.ndarray:
    """Whether k/n ≥ threshold for k ~ Binomial(n, p), per element of p (…, n_cfg), in exactly
    that distribution, drawing k only where the outcome is in doubt.

    The rule sees only whether a replicate's rate reaches the threshold: a Bernoulli(π), with
    π = P(k ≥ m) = I_p(m, n − m + 1) increasing in p. Per configuration, p_low and p_high are
    where π = 1e-12 and 1 − π = 1e-12. Between them (the band's edges, a few per cent of the
    draws) k is drawn. Elsewhere the outcome is U < π for a uniform U, which U alone decides
    (False below p_low, True above p_high) unless U falls within 1e-12 of the end it does not
    decide: each such element is one with chance 1e-12, so how many there are is drawn
    (Binomial(count, 1e-12), nearly always 0), then which ones, then their U within that
    1e-12, compared with π itself.
    """
    n = np.asarray(n, dtype=np.int64)
    m = np.ceil(threshold * n).astype(np.int64)
    m = np.where((m - 1) / n >= threshold, m - 1, m)  # the least k with k / n ≥ threshold, in
    m = np.where(m / n < threshold, m + 1, m)         # the same floating-point division
    m = np.clip(m, 1, n).astype(float)
    b = n - m + 1.0
    p_low = _shrink_into(special.betaincinv(m, b, _CERTAIN), m, b, lambda pi: pi <= _CERTAIN, -1)
    p_high = _shrink_into(special.betaincinv(m, b, 1.0 - _CERTAIN), m, b,
                          lambda pi: 1.0 - pi <= _CERTAIN, +1)
    # C order: the draws below write through flat views of `feasible`, which a reshape of an
    # array in any other order (a column selection of the band's draws) would silently copy.
    p = np.ascontiguousarray(p, dtype=float)
    feasible = p > p_high
    decided = p < p_low
    decided |= feasible
    flat_p = p.reshape(-1)
    flat = feasible.reshape(-1)
    shape = np.broadcast_shapes(p.shape, np.shape(n))

    def per_config(values: np.ndarray, where: np.ndarray) -> np.ndarray:
        if values.ndim <= 1:  # one value per configuration, along the last axis of p
            return np.broadcast_to(values, p.shape[-1:])[where % max(p.shape[-1], 1)]
        return np.broadcast_to(values, shape).reshape(-1)[where]

    edge = np.flatnonzero(~decided)
    if edge.size:
        n_edge = per_config(n, edge)
        flat[edge] = rng.binomial(n_edge, flat_p[edge]) / n_edge >= threshold
    n_decided = flat.size - edge.size
    doubtful = int(rng.binomial(n_decided, _CERTAIN)) if n_decided else 0
    if doubtful:  # U within 1e-12 of the end it does not decide: compare it with π
        where = np.flatnonzero(decided)[rng.choice(n_decided, doubtful, replace=False)]
        offset = rng.random(doubtful) * _CERTAIN
        u = np.where(flat[where], 1.0 - _CERTAIN + offset, offset)
        pi = special.betainc(per_config(m, where), per_config(b, where), flat_p[where])
        flat[where] = u < pi
    return feasible


def _shrink_into(p0: np.ndarray, m: np.ndarray, b: np.ndarray, holds, direction: int) -> np.ndarray:
    """p0 moved (away from the threshold) until `holds(π(p))`: betaincinv is accurate to a few
    ulp, and the bound must hold exactly for the draw to stay exact."""
    p = np.nan_to_num(np.asarray(p0, dtype=float), nan=0.0 if direction < 0 else 1.0)
    for _ in range(60):
        bad = ~holds(special.betainc(m, b, p))
        if not bad.any():
            break
        p = np.where(bad, p * (1.0 - 1e-6) if direction < 0 else 1.0 - (1.0 - p) * (1.0 - 1e-6), p)
    return p


def validate_rule(threshold: float, x_fraction: float) -> None:
    """The rule's parameters: threshold and x fraction in (0, 1]."""
    if not (math.isfinite(threshold) and 0.0 < threshold <= 1.0):
        raise InputError(f"threshold must be in (0, 1], got {threshold}")
    if not (math.isfinite(x_fraction) and 0.0 < x_fraction <= 1.0):
        raise InputError(f"x fraction must be in (0, 1], got {x_fraction}")


@one_blas_thread
def threshold_fit(df: pd.DataFrame | ConfigCounts, threshold: float = DEFAULT_THRESHOLD,
                  x_fraction: float = DEFAULT_X_FRACTION, *, n_boot: int = DEFAULT_N_BOOT,
                  seed: int = 0, band: BandFit | str | None = None,
                  variant: tuple[str, np.ndarray] | None = None) -> LawFit:
    """The paper's fit; with n_boot > 0, intervals from the band model's parametric bootstrap.

    `band` is a fitted BandFit of the same data (one is fitted when needed and not given), or
    an error message string saying why none could be fitted. `variant` is the band model's
    variant chosen for these data (model/fit.py) and draws of its success probabilities at the
    tested configurations (n_boot × n_configs, from its posterior): where the plain band is
    rejected for what that variant has (a lopsided or curved band), the bootstrap draws from it.
    """
    validate_rule(threshold, x_fraction)
    configs = df if isinstance(df, ConfigCounts) else count_configs(df)
    feasible = configs.rate >= threshold
    z_f, t_f = configs.z_mm[feasible], configs.theta_deg[feasible]
    if feasible.sum() < 2 or np.ptp(z_f) == 0:
        raise InputError(f"{int(feasible.sum())} feasible configuration(s) at rate ≥ {threshold}"
                         " span too little z to fit a line")
    observed = apply_rule(feasible, configs, x_fraction)
    slope, intercept = float(observed.slope[0]), float(observed.intercept[0])
    r2, resid_sd = r2_about_line(z_f, t_f, slope, intercept)
    per_x = feasible.astype(float) @ onehot_x(configs)
    grid = configs.grid_x_mm
    z_mid = mid_z_mm(configs)
    slope_ci = intercept_ci = mid_ci = NAN_PAIR
    x_ci = (NAN_PAIR, NAN_PAIR)
    x_freq: tuple = ((), ())
    note: str | None = "intervals not computed (--n-boot 0)"
    method = ""
    if n_boot > 0:
        note, reps, source = _bootstrap(configs, threshold, x_fraction, n_boot, seed, band, variant)
        if reps is not None:
            est, truth = reps
            slope_ci = corrected_interval(slope, est.slope, truth.slope)
            intercept_ci = corrected_interval(intercept, est.intercept, truth.intercept)
            mid = slope * z_mid + intercept
            mid_ci = corrected_interval(mid, est.slope * z_mid + est.intercept,
                                        truth.slope * z_mid + truth.intercept)
            x_ci = (_x_range(est.x_low_mm, float(observed.x_low_mm[0])),
                    _x_range(est.x_high_mm, float(observed.x_high_mm[0])))
            x_freq = (end_frequency(est.x_low_mm, grid), end_frequency(est.x_high_mm, grid))
            method = (f"parametric bootstrap from {source} ({n_boot} replicates), "
                      "bias-corrected for the rule's estimand")
            if not all(math.isfinite(v) for v in (*slope_ci, *intercept_ci)):
                note = "too many bootstrap replicates had no feasible line"
                slope_ci = intercept_ci = mid_ci = NAN_PAIR
    return LawFit(
        method="threshold",
        n_feasible=int(feasible.sum()),
        slope_deg_per_mm=slope,
        intercept_deg=intercept,
        r2=r2,
        slope_ci95=slope_ci,
        intercept_ci95=intercept_ci,
        x_interval_mm=(float(observed.x_low_mm[0]), float(observed.x_high_mm[0])),
        x_interval_ci95_mm=x_ci,
        residual_sd_deg=resid_sd,
        **grid_fields(configs, threshold, x_fraction, per_x),
        theta_mid_ci95=mid_ci,
        ci_method=method,
        ci_note=note,
        x_end_frequency=x_freq,
    )


def _x_range(values: np.ndarray, estimate: float) -> tuple[float, float]:
    """Percentile range of replicate end points, widened to hold the estimate."""
    lo, hi = percentile_ci95(values)
    if not math.isfinite(lo):
        return NAN_PAIR
    return min(lo, estimate), max(hi, estimate)


def _bootstrap(configs: ConfigCounts, threshold: float, x_fraction: float, n_boot: int,
               seed: int, band: BandFit | str | None, variant: tuple[str, np.ndarray] | None = None,
               ) -> tuple[str | None, tuple[RuleLines, RuleLines] | None, str]:
    """(reason there are none, (estimator replicates, estimand replicates), what they were drawn from)."""
    from flexflip_cli.analysis.checks import VARIANT_TERMS, band_misfit

    plain = "the band model"
    if band is None:
        try:
            band = band_fit(configs, threshold, x_fraction, n_draws=n_boot, seed=seed)
        except InputError as exc:
            band = str(exc)
    if isinstance(band, str):
        return f"no interval: the band model the bootstrap draws from cannot be fitted ({band})", None, plain
    misfit = band_misfit(band)
    p_true = None
    source = plain
    if misfit and variant is not None and variant[0] in VARIANT_TERMS:
        # The plain band is rejected; the variant chosen for these data has the rejected term.
        from flexflip_cli.analysis.checks import misfit_given

        remaining = misfit_given(band, variant[0])
        if not remaining:
            p_true, source = variant[1][:n_boot], f"the band model's {variant[0]} variant (its posterior)"
            misfit = None
    if misfit:
        hint = ("; `--method band --shape auto` fits its asymmetric or curved variant"
                if any(term in misfit for term in VARIANT_TERMS.values()) else "")
        return f"no interval: the band model does not describe these data ({misfit}){hint}", None, plain
    if p_true is None and (band.draws is None or band.design is None):
        return "no interval: the band model was fitted without parameter draws", None, plain
    rng = np.random.default_rng(seed + 1)
    if p_true is not None:
        pass
    elif band.draw_probabilities is not None:
        p_true = band.draw_probabilities[:n_boot]
    else:
        p_true = band.design.probabilities(band.draws[:n_boot])
    # The estimand's rule (products over draws × configurations) beside the estimator's draws.
    estimator, estimand = side_by_side(
        lambda: apply_rule(draw_feasible(rng, configs.n, p_true, threshold), configs, x_fraction),
        lambda: apply_rule(p_true >= threshold, configs, x_fraction))
    return None, (estimator, estimand), source
