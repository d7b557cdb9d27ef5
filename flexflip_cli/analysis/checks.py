"""Checks that say when the band model does not describe the data, and when methods disagree.

- Calibration per x: observed against predicted successes in bins of the predicted rate within
  thirds of the z range, Pearson X² with its p-value from a scaled χ² (Satterthwaite) that has
  the statistic's mean and variance under binomial counts at the fitted rates (the plain χ²
  approximation is poor with five trials per configuration; see calibration_checks).
- Shape: likelihood-ratio tests (χ²₁) of the band against the band with one more term: `skew`
  (wider on one side of the centre line: lopsided), `curvature` (a centre line curved in z) and
  `peak_z` (a peak that changes with z).
- Agreement: the threshold and band lines compared through their 95 % intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
# scipy.special's distribution functions (what scipy.stats computes them with), not scipy.stats:
# a fit's start-up does not load all of scipy.stats for three of them.
from scipy import special

from flexflip_cli.analysis.band import EXTENSIONS, BandFit, fit_band_model
from flexflip_cli.analysis.law import LawFit
from flexflip_cli.analysis.threads import one_blas_thread

N_SIM = 400       # simulated sets for the calibration check's bins of rare outcomes
WARN_P = 0.01      # a check below this warns
REJECT_P = 0.001   # below this the band model is taken not to describe the data
_BIN_EDGES = np.array([0.0, 0.05, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0 + 1e-9])
_SHAPE_WORDS = {
    "skew": "lopsided (the band is wider on one side of its centre line)",
    "curvature": "curved (the centre line bends in z)",
    "peak_z": "a peak that changes with z",
}
_EXT_UNITS = {"skew": "log width ratio above/below", "curvature": "deg/mm²",
              "peak_z": "logit per 10 mm"}


@dataclass(frozen=True)
class CalibrationCheck:
    """Observed against predicted successes at one x (or over all x when x_mm is NaN)."""

    x_mm: float
    statistic: float
    p_value: float
    bins: int


@dataclass(frozen=True)
class ShapeCheck:
    """Likelihood-ratio test of one added term of the band."""

    term: str
    estimate: float
    lr_statistic: float
    p_value: float


@dataclass(frozen=True)
class BandChecks:
    calibration: tuple[CalibrationCheck, ...]
    overall: CalibrationCheck
    shape: tuple[ShapeCheck, ...]

    def warnings(self, explained: tuple[str, ...] = ()) -> list[str]:
        """One line per failed check; shape terms in `explained` (a variant fitted has them) are left out."""
        out = []
        bad_x = [c for c in self.calibration if c.p_value < WARN_P / max(len(self.calibration), 1)]
        if self.overall.p_value < WARN_P or bad_x:
            where = ", ".join(f"x = {c.x_mm:g} (p = {c.p_value:.3g})" for c in bad_x) or \
                f"overall p = {self.overall.p_value:.3g}"
            out.append(f"band model: observed rates do not match the predicted ones at {where}")
        for s in self.shape:
            if s.p_value < WARN_P and s.term not in explained:
                out.append(f"band model: the data look {_SHAPE_WORDS[s.term]} "
                           f"(likelihood-ratio p = {s.p_value:.2g})")
        return out

    def misfit(self, explained: tuple[str, ...] = ()) -> str | None:
        """Why the band model does not describe the data (p < REJECT_P), or None; terms in
        `explained` (a variant of the model has them) are not reasons."""
        reasons = [f"{s.term} p = {s.p_value:.2g}" for s in self.shape
                   if s.p_value < REJECT_P and s.term not in explained]
        if self.overall.p_value < REJECT_P:
            reasons.append(f"calibration p = {self.overall.p_value:.2g}")
        return "; ".join(reasons) or None

    def to_json(self) -> dict[str, object]:
        return {
            "calibration_per_x": [
                {"x_mm": c.x_mm, "statistic": _num(c.statistic), "p_value": _num(c.p_value),
                 "bins": c.bins} for c in self.calibration],
            "calibration_overall": {"statistic": _num(self.overall.statistic),
                                    "p_value": _num(self.overall.p_value),
                                    "test": "Pearson X² over bins of predicted rate × thirds of z, "
                                            "scaled χ² tail with the statistic's mean and variance "
                                            f"(exact, and from {N_SIM} simulated sets for bins of rare "
                                            "outcomes)"},
            "shape": [{"term": s.term, "meaning": _SHAPE_WORDS[s.term],
                       "estimate": _num(s.estimate), "unit": _EXT_UNITS[s.term],
                       "lr_statistic": _num(s.lr_statistic), "p_value": _num(s.p_value)}
                      for s in self.shape],
        }


def _num(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _pearson(obs: np.ndarray, n: np.ndarray, p: np.ndarray, bin_of: np.ndarray,
             n_bins: int) -> np.ndarray:
    """Pearson X² per row of `obs` (…, n_bins), the observed successes per bin of predicted
    rate, against the cells (n, p) that `bin_of` assigns to those bins."""
    obs = np.atleast_2d(obs)
    exp = np.bincount(bin_of, weights=n * p, minlength=n_bins)
    var = np.bincount(bin_of, weights=n * p * (1.0 - p), minlength=n_bins)
    use = var > 1e-9
    return (((obs[:, use] - exp[use]) ** 2) / var[use]).sum(axis=1)


def _successes_per_group(k: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Sum of each row of k (rows, n_cfg) per group of configurations: (rows, n_groups), in one
    bincount over every row. k holds whole numbers, so the sums are exact in any order."""
    k = np.atleast_2d(k)
    rows = np.arange(k.shape[0])[:, None] * n_groups
    return np.bincount((rows + group).ravel(), weights=k.ravel(),
                       minlength=k.shape[0] * n_groups).reshape(k.shape[0], n_groups)


def _tail(observed: float, mean: float, var: float) -> float:
    """Upper-tail p-value of `observed` through a scaled χ² with the statistic's mean and
    variance under the fitted model (Satterthwaite)."""
    if not (mean > 0 and var > 0):
        return 1.0 if observed <= mean + 1e-9 else 0.0
    scale, dof = var / (2.0 * mean), 2.0 * mean * mean / var
    return float(special.chdtrc(dof, observed / scale))


def _pearson_moments(n: np.ndarray, p: np.ndarray, bin_of: np.ndarray,
                     n_bins: int) -> tuple[float, float]:
    """Mean and variance of `_pearson`'s X² when every cell's successes are Binomial(n, p).

    Each used bin adds Z² with Z = (S − E[S]) / sd(S) for S a sum of independent binomials:
    E[Z²] = 1 and Var(Z²) = 2 + κ₄(S) / Var(S)², where κ₄(S) = Σ n·p·q·(1 − 6·p·q) is the sum
    of the cells' fourth cumulants. Bins hold disjoint cells, so their terms are independent
    and the moments add: exactly what simulating the counts at the fitted rates estimates,
    without the simulation's noise or its cost.
    """
    pq = p * (1.0 - p)
    var = np.bincount(bin_of, weights=n * pq, minlength=n_bins)
    kappa4 = np.bincount(bin_of, weights=n * pq * (1.0 - 6.0 * pq), minlength=n_bins)
    use = var > 1e-9
    return float(use.sum()), float(np.sum(2.0 + kappa4[use] / var[use] ** 2))


_SPARSE = 1e-3  # below this chance of seeing the rarer outcome at all, a count is drawn by U alone


def simulated_successes(rng: np.random.Generator, n: np.ndarray, p: np.ndarray,
                        n_sets: int) -> np.ndarray:
    """Successes of `n_sets` simulated repeats of every configuration: (n_sets, n_cfg) floats
    (a view of a configuration-major array), each an independent Binomial(n, p) draw.

    Per configuration, the rarer outcome (success where p ≤ ½, failure above) happens at least
    once with chance π₀ = 1 − (1 − min(p, 1 − p))ⁿ. Where π₀ ≤ 1e-3 (far off the band, or on
    a peak near 1) nearly every set counts none: how many sets see it is drawn
    (Binomial(n_sets, π₀)), then which sets, then each one's count from its law given ≥ 1 (by
    inversion). Elsewhere the counts are binomial draws, configuration by configuration (numpy
    keeps the set-up of its binomial sampler while n and p stay the same).
    """
    n = np.asarray(n, dtype=np.int64)
    p = np.asarray(p, dtype=float)
    flip = p > 0.5
    rare_p = np.where(flip, 1.0 - p, p)
    pi0 = -np.expm1(n * np.log1p(-rare_p))
    sparse = pi0 <= _SPARSE
    out = np.empty((p.size, n_sets))
    dense = ~sparse
    out[dense] = rng.binomial(n[dense, None], p[dense, None], size=(int(dense.sum()), n_sets))
    cells = np.flatnonzero(sparse)
    if cells.size:
        out[cells] = np.where(flip[cells], n[cells], 0)[:, None]
        seen = rng.binomial(n_sets, pi0[cells])
        if seen.any():
            c = np.repeat(cells, seen)
            sets = np.concatenate([rng.choice(n_sets, m, replace=False) for m in seen[seen > 0]])
            counts = _count_given_one(n[c], rare_p[c], rng.random(c.size), pi0[c])
            out[c, sets] = np.where(flip[c], n[c] - counts, counts)
    return out.T


def _count_given_one(n: np.ndarray, p: np.ndarray, v: np.ndarray, pi0: np.ndarray) -> np.ndarray:
    """Inverse of the Binomial(n, p) law given K ≥ 1 at uniform v: the least k ≥ 1 with
    P(K > k) ≤ (1 − v)·P(K ≥ 1)."""
    level = (1.0 - v) * pi0
    k = np.ones(n.size)
    undecided = np.ones(n.size, dtype=bool)
    while undecided.any():  # rarely more than one round: K ≥ 2 has chance ≲ n·p / 2 here
        above = special.bdtrc(k[undecided], n[undecided].astype(np.int64), p[undecided]) > level[undecided]
        idx = np.flatnonzero(undecided)
        k[idx[above]] += 1.0
        undecided[idx[~above]] = False
        undecided &= k < n
    return k


def calibration_checks(fit: BandFit, seed: int = 0) -> tuple[tuple[CalibrationCheck, ...],
                                                             CalibrationCheck]:
    """Per-x and overall calibration tests of the fitted band.

    The null distribution of each X² is a scaled χ² with the statistic's mean and variance
    under binomial counts at the fitted rates. Bins whose count varies by at least one success
    (Var(S) ≥ 1) add their exact moments (`_pearson_moments`: their terms' kurtosis is
    bounded). The other bins, far off the band or on a peak near 1, are dominated by outcomes
    too rare to count on: the moments of their share come from N_SIM simulated sets, as the
    typical data set sees them, so one success where the model says almost none weighs
    against the model instead of inflating the variance it is judged by.
    """
    configs = fit.configs
    p = np.clip(fit.predicted(), 1e-9, 1 - 1e-9)
    n_rate_bins = _BIN_EDGES.size - 1
    rate_bin = np.clip(np.searchsorted(_BIN_EDGES, p, side="right") - 1, 0, n_rate_bins - 1)
    # Bins of predicted rate within thirds of the z range, so a misfit confined to some z is
    # not averaged away by the cells elsewhere that share its predicted rate.
    z = configs.z_mm
    z_third = np.minimum((3 * (z - z.min()) / max(np.ptp(z), 1e-9)).astype(int), 2)
    bin_of = rate_bin + n_rate_bins * z_third
    n_bins = 3 * n_rate_bins
    x_index = np.searchsorted(configs.grid_x_mm, configs.x_mm)
    group, n_groups = x_index * n_bins + bin_of, configs.grid_x_mm.size * n_bins
    obs_bins = _successes_per_group(configs.k.astype(float), group, n_groups)[0]
    n = configs.n.astype(float)
    regular_group = np.bincount(group, weights=n * p * (1.0 - p), minlength=n_groups) >= 1.0
    regular = regular_group[group]
    # Simulated sets of the cells in the other bins only, summed per (x, bin) and set.
    rng = np.random.default_rng(seed)
    rare = np.flatnonzero(~regular)
    sims = simulated_successes(rng, configs.n[rare], p[rare], N_SIM)
    sim_bins = np.bincount((group[rare, None] * N_SIM + np.arange(N_SIM)).ravel(),
                           weights=sims.T.ravel(), minlength=n_groups * N_SIM,
                           ).reshape(n_groups, N_SIM).T
    per_x = []
    totals = np.zeros(3)  # observed X², exact mean and variance of the regular bins, over all x
    total_sim = np.zeros(N_SIM)  # the simulated bins' X², per set, over all x
    for j, x in enumerate(configs.grid_x_mm):
        sel = x_index == j
        at_x = slice(j * n_bins, (j + 1) * n_bins)
        stat = float(_pearson(obs_bins[at_x], configs.n[sel], p[sel], bin_of[sel], n_bins)[0])
        reg = sel & regular
        mean, var = _pearson_moments(n[reg], p[reg], bin_of[reg], n_bins)
        irr = sel & ~regular
        sim = _pearson(sim_bins[:, at_x], configs.n[irr], p[irr], bin_of[irr], n_bins) \
            if irr.any() else np.zeros(N_SIM)
        totals += (stat, mean, var)
        total_sim += sim
        per_x.append(CalibrationCheck(float(x), stat, _tail(stat, mean + sim.mean(), var + sim.var(ddof=1)),
                                      int(np.unique(bin_of[sel]).size)))
    p_all = _tail(totals[0], totals[1] + total_sim.mean(), totals[2] + total_sim.var(ddof=1))
    overall = CalibrationCheck(math.nan, float(totals[0]), p_all, int(np.unique(bin_of).size))
    return tuple(per_x), overall


def shape_checks(fit: BandFit) -> tuple[ShapeCheck, ...]:
    """Likelihood-ratio test of each added term, each fitted from the base model's optimum."""
    out = []
    floor_fixed = None if fit.floor_identified else 0.0
    base = replace(fit.model)
    for term in EXTENSIONS:
        design, beta, nll, _ = fit_band_model(fit.configs, active=(term,), start=base,
                                              floor_fixed=floor_fixed)
        lr = max(2.0 * (fit.neg_log_likelihood - nll), 0.0)
        out.append(ShapeCheck(term, float(beta[design.ext_index(term)]), lr,
                              float(special.chdtrc(1, lr))))
    return tuple(out)


@one_blas_thread
def check_band(fit: BandFit, seed: int = 0) -> BandChecks:
    """All model checks of a band fit; computed once per fit and kept with it."""
    cached = fit.cache.get("checks")
    if cached is None:
        per_x, overall = calibration_checks(fit, seed)
        cached = BandChecks(per_x, overall, shape_checks(fit))
        fit.cache["checks"] = cached
    return cached


def band_misfit(fit: BandFit, explained: tuple[str, ...] = ()) -> str | None:
    """Why the band model does not describe the data, or None (terms in `explained` excepted)."""
    return check_band(fit).misfit(explained)


# The check's term each variant of the band model (model/band.py) has as a parameter.
VARIANT_TERMS = {"asymmetric": "skew", "curved": "curvature"}


def shape_checks_given(fit: BandFit, term: str) -> tuple[ShapeCheck, ...]:
    """The likelihood-ratio test of each other added term on the model that has `term` (a
    variant's): a curved band seen through a straight line also looks like a peak changing with
    z, which the curved band no longer needs."""
    key = f"shape_given_{term}"
    if key not in fit.cache:
        floor_fixed = None if fit.floor_identified else 0.0
        design, beta, nll_base, _ = fit_band_model(fit.configs, active=(term,), start=replace(fit.model),
                                                   floor_fixed=floor_fixed)
        base = design.unpack(beta)
        out = []
        for other in EXTENSIONS:
            if other == term:
                continue
            active = tuple(e for e in EXTENSIONS if e in (term, other))
            d2, b2, nll, _ = fit_band_model(fit.configs, active=active, start=base, floor_fixed=floor_fixed)
            lr = max(2.0 * (nll_base - nll), 0.0)
            out.append(ShapeCheck(other, float(b2[d2.ext_index(other)]), lr, float(special.chdtrc(1, lr))))
        fit.cache[key] = tuple(out)
    return fit.cache[key]


def misfit_given(fit: BandFit, variant: str) -> str | None:
    """Why the band model's `variant` (asymmetric, curved) does not describe the data either: the
    other shape terms tested on it; None when nothing rejects it."""
    reasons = [f"{s.term} p = {s.p_value:.2g}" for s in shape_checks_given(fit, VARIANT_TERMS[variant])
               if s.p_value < REJECT_P]
    # The calibration check is the plain band's, which a lopsided or curved band fails for the very
    # term the variant has; it is not a reason against the variant.
    return "; ".join(reasons) or None


def disagreement(threshold: LawFit, band: LawFit, x_interval: bool = True) -> list[str]:
    """Warnings where the two methods' 95 % intervals do not overlap, and (with `x_interval`)
    where their x intervals differ."""
    out = []
    for name, a, b, ca, cb, unit in (
        ("slope", threshold.slope_deg_per_mm, band.slope_deg_per_mm, threshold.slope_ci95,
         band.slope_ci95, "deg/mm"),
        (f"θ̂ at z = {band.z_mid_mm:g} mm", threshold.theta_mid_deg, band.theta_mid_deg,
         threshold.theta_mid_ci95, band.theta_mid_ci95, "°"),
    ):
        if not all(math.isfinite(v) for v in (*ca, *cb)):
            continue
        if ca[1] < cb[0] or cb[1] < ca[0]:
            out.append(f"threshold and band disagree beyond their intervals on the {name}: "
                       f"{a:+.3f} [{ca[0]:+.3f}, {ca[1]:+.3f}] against {b:+.3f} "
                       f"[{cb[0]:+.3f}, {cb[1]:+.3f}] {unit} (thresholding is pulled toward the "
                       "side of a clipped θ range with more room; see docs/methods/fit.md, or a wrong band "
                       "shape biases the band model — look at --plot)")
    ends = (threshold.x_interval_mm, band.x_interval_mm)
    if x_interval and all(math.isfinite(v) for pair in ends for v in pair) and ends[0] != ends[1]:
        out.append(f"threshold and band give different x intervals: {ends[0][0]:g}–{ends[0][1]:g} mm against "
                   f"{ends[1][0]:g}–{ends[1][1]:g} mm (the band model's verdicts say which x are undecided "
                   "or at the cut; see --method band)")
    return out
