"""What the band model's posterior says: the law with its 95 % intervals and the x interval, with a
verdict for every grid x.

The x interval is the paper's rule applied to the model: the contiguous run of grid x around the
best whose feasible-cell count stays ≥ x_fraction × the best's, counted over every cell of the grid
(tested or not) from the model's success probabilities. By default (x rule `grid`) a cell counts as
the probability that a full grid's threshold method finds it feasible, P(Binomial(R, p) ≥
⌈threshold·R⌉) with R the grid's repeats: the count a full grid expects, so the interval is the
one a full grid most likely reports. With x rule `rates` a cell counts when p ≥ threshold.

The rule jumps when one x's count/best crosses the cut, so an x that sits on the cut is decided by
no finite run. Every x therefore gets a verdict with its P(in), in an indifference zone of
±tolerance around the cut (verdict() below): `in` or `out` when the posterior says so, or when
only that answer keeps the chance of an error beyond the tolerance below 1 − p_target; `at the
cut` when its count/best lies within the tolerance of the cut on both sides (either answer is then
within it); `undecided` otherwise (more trials would tell). The interval reported is the run of
x that are `in`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import betainc, expit

from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.model.band import Frame, Particles, weighted_quantile

X_RULES = ("grid", "rates")
VERDICTS = ("in", "out", "at the cut", "undecided")
DEFAULT_X_TOLERANCE = 0.05
DEFAULT_P_TARGET = 0.9


@dataclass(frozen=True)
class Candidates:
    """The grid's configurations (row i = config index i) and their grid indices."""

    xs: np.ndarray
    zs: np.ndarray
    thetas: np.ndarray
    configs: np.ndarray
    index: np.ndarray  # (n, 3) integer grid indices (ix, iz, iθ)
    repeats: int = 5   # trials per configuration of the full grid (the `grid` x rule's R)
    x_shape: str = "smooth"

    @classmethod
    def from_axes(cls, xs: np.ndarray, zs: np.ndarray, thetas: np.ndarray, repeats: int = 5,
                  x_shape: str = "smooth") -> Candidates:
        xs, zs, thetas = (np.unique(np.asarray(v, float)) for v in (xs, zs, thetas))
        idx = np.stack(np.meshgrid(np.arange(xs.size), np.arange(zs.size), np.arange(thetas.size),
                                   indexing="ij"), axis=-1).reshape(-1, 3)
        configs = np.column_stack([xs[idx[:, 0]], zs[idx[:, 1]], thetas[idx[:, 2]]])
        return cls(xs, zs, thetas, configs, idx, int(repeats), x_shape)

    @property
    def frame(self) -> Frame:
        return Frame.from_axes(self.xs, self.zs, self.thetas, self.x_shape)

    def __len__(self) -> int:
        return self.configs.shape[0]


def feasible_counts(p: np.ndarray, cand: Candidates, threshold: float, repeats: int | None) -> np.ndarray:
    """Each particle's feasible-cell count per grid x (m, n_x) from its probabilities p (m, n_candidates).

    repeats None: the cells with p ≥ threshold (the rule on the rates). repeats R: the count the full
    grid's threshold method expects, each cell weighted by P(Binomial(R, p) ≥ ⌈threshold·R⌉).
    """
    if repeats is None:
        cells = (p >= threshold).astype(float)
    else:
        k = math.ceil(threshold * repeats - 1e-9)
        # P(X ≥ k) for X ~ Binomial(R, p) is the regularised incomplete beta I_p(k, R − k + 1).
        cells = betainc(k, repeats - k + 1, np.clip(p, 0.0, 1.0)) if k > 0 else np.ones_like(p)
    return cells.reshape(p.shape[0], cand.xs.size, -1).sum(axis=2)


def feasible_ratio(counts: np.ndarray) -> np.ndarray:
    """Each particle's feasible-cell count per grid x over its best x's count (m, n_x); 0 where none."""
    best = counts.max(axis=1, keepdims=True)
    return np.divide(counts, best, out=np.zeros_like(counts), where=best > 0)


def x_intervals(p: np.ndarray, cand: Candidates, threshold: float, x_fraction: float,
                repeats: int | None = None, counts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index bounds (inclusive) of each particle's x interval; (−1, −1) where no cell reaches the
    threshold (whichever the count: a band below it has no feasible configuration to report).

    p is (m, n_candidates); the best x is the first maximum of the feasible count (`counts`, when
    already computed by feasible_counts with the same arguments).
    """
    if counts is None:
        counts = feasible_counts(p, cand, threshold, repeats)
    lo, hi = x_interval_from_counts(counts, x_fraction)
    empty = ~(p >= threshold).any(axis=1)
    return np.where(empty, -1, lo), np.where(empty, -1, hi)


def verdict(p_in: float, p_not_below: float, p_not_above: float, p_target: float) -> str:
    """An x's verdict from P(in the interval), P(count/best ≥ cut − tolerance) and P(count/best ≤
    cut + tolerance), an indifference zone around the cut as in sequential tests: `in` or `out`
    when the posterior says so with P ≥ p_target, or when the other answer would be wrong by more
    than the tolerance with P ≤ 1 − p_target (the answer is then right, or within the
    tolerance); `at the cut` when neither answer would be (the count lies within the tolerance of
    the cut); `undecided` otherwise."""
    if p_in >= p_target:
        return "in"
    if p_in <= 1.0 - p_target:
        return "out"
    if p_not_below >= p_target and p_not_above >= p_target:
        return "at the cut"
    # One side only: the chance of an error beyond the tolerance is held to half the other calls'
    # (an early, sparse posterior is where a one-sided call would otherwise go wrong).
    strict = 1.0 - 0.5 * (1.0 - p_target)
    if p_not_below >= strict:
        return "in"
    if p_not_above >= strict:
        return "out"
    return "undecided"


def in_interval(verdicts: tuple[tuple[float, str, float], ...]) -> tuple[float, float] | None:
    """The span of the x whose verdict is `in` (mm), or None."""
    xs = [x for x, v, _ in verdicts if v == "in"]
    return (min(xs), max(xs)) if xs else None


@dataclass(frozen=True)
class Summary:
    """What the posterior says about the targets (deg/mm, deg, mm)."""

    n_trials: int
    slope: float
    slope_ci95: tuple[float, float]
    theta_mid: float
    theta_mid_ci95: tuple[float, float]
    z_mid_mm: float
    intercept: float
    intercept_ci95: tuple[float, float]
    x_interval_mm: tuple[float, float] | None
    p_interval: float
    floor: float
    ess: float
    # Per grid x: (x mm, P(x inside the interval), 5 % and 95 % posterior quantiles of its
    # feasible-cell count over the best x's): which x keep the interval from settling, and by how much.
    x_membership: tuple[tuple[float, float, float, float], ...] = ()
    # Per grid x: (x mm, verdict, P(in)), with the tolerance around the cut the verdicts used.
    x_verdicts: tuple[tuple[float, str, float], ...] = ()
    x_tolerance: float | None = None
    # The band variant's own parameter: (variant, name, mean, 95 % interval), e.g. a curvature.
    variant: tuple[str, str, float, tuple[float, float]] | None = None

    def undecided_x(self, p_target: float) -> list[tuple[float, float]]:
        """The grid x whose membership is not yet decided either way at p_target: (x mm, P(in))."""
        return [(x, p) for x, p, _, _ in self.x_membership if 1.0 - p_target < p < p_target]

    @property
    def x_interval_in_mm(self) -> tuple[float, float] | None:
        """The span of the x whose verdict is `in`."""
        return in_interval(self.x_verdicts)

    @property
    def slope_half_width(self) -> float:
        return 0.5 * (self.slope_ci95[1] - self.slope_ci95[0])

    @property
    def theta_half_width(self) -> float:
        return 0.5 * (self.theta_mid_ci95[1] - self.theta_mid_ci95[0])

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "n_trials": self.n_trials,
            "slope_deg_per_mm": round(self.slope, 5),
            "slope_ci95": [round(v, 5) for v in self.slope_ci95],
            "slope_half_width": round(self.slope_half_width, 5),
            "theta_mid_deg": round(self.theta_mid, 4),
            "theta_mid_ci95": [round(v, 4) for v in self.theta_mid_ci95],
            "theta_half_width": round(self.theta_half_width, 4),
            "z_mid_mm": self.z_mid_mm,
            "intercept_deg": round(self.intercept, 4),
            "intercept_ci95": [round(v, 4) for v in self.intercept_ci95],
            "x_interval_mm": list(self.x_interval_mm) if self.x_interval_mm else None,
            "p_interval": round(self.p_interval, 4),
            "floor": round(self.floor, 4),
            "ess": round(self.ess, 1),
            "x_membership": [{"x_mm": x, "p_in": round(p, 4), "ratio_q05": round(lo, 4), "ratio_q95": round(hi, 4)}
                             for x, p, lo, hi in self.x_membership],
        }
        if self.variant is not None:
            variant, name, value, (lo, hi) = self.variant
            out["band_variant"] = {"variant": variant, name: round(value, 6), f"{name}_ci95": [round(lo, 6), round(hi, 6)]}
        if self.x_tolerance is not None:
            out["x_tolerance"] = self.x_tolerance
            out["x_verdicts"] = verdicts_json(self.x_verdicts)
            in_span = self.x_interval_in_mm
            out["x_interval_in_mm"] = list(in_span) if in_span else None
        return out


def verdicts_json(verdicts: tuple[tuple[float, str, float], ...]) -> list[dict[str, object]]:
    return [{"x_mm": x, "verdict": v, "p_in": round(p, 4)} for x, v, p in verdicts]


@dataclass(frozen=True)
class Evaluated:
    """The posterior evaluated on the grid's cells: its summary and what the design reuses."""

    summary: Summary
    p: np.ndarray             # (m, n_candidates) the particles' success probabilities
    weight: np.ndarray        # (m,) the particles' weights, matching p
    interval_label: np.ndarray  # (m,) which x interval each particle gives (a code)
    inside: np.ndarray        # (m, n_x) whether each x lies in each particle's interval
    zone: np.ndarray | None = None  # (m, n_x) 0 below the indifference zone, 1 in it, 2 above


def _variant(frame, beta: np.ndarray, w: np.ndarray):
    if frame.variant == "curved":
        v, name = beta[:, frame.extra_index], "curvature_deg_per_mm2"
    elif frame.variant == "asymmetric":
        v, name = np.exp(beta[:, frame.extra_index]), "width_ratio_above_to_below"
    else:
        return None
    return frame.variant, name, float(w @ v), _ci(v, w)


def _ci(values: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    lo, hi = weighted_quantile(values, w, np.array([0.025, 0.975]))
    return float(lo), float(hi)


def evaluate(particles: Particles, cand: Candidates, n_trials: int, threshold: float, x_fraction: float,
             x_rule: str = "grid", x_tolerance: float | None = DEFAULT_X_TOLERANCE,
             p_target: float = DEFAULT_P_TARGET) -> Evaluated:
    """The posterior's summary of the law and the x interval over every cell of `cand` (the x
    interval counted by `x_rule`, one of X_RULES; verdicts when `x_tolerance` is given)."""
    particles = particles.trimmed()
    w = particles.weight
    beta = particles.beta
    frame = particles.frame
    p = particles.probability(cand.configs[:, 0], cand.configs[:, 1], cand.configs[:, 2])
    counts = feasible_counts(p, cand, threshold, cand.repeats if x_rule == "grid" else None)
    lo, hi = x_intervals(p, cand, threshold, x_fraction, counts=counts)
    code = (lo + 1) * (cand.xs.size + 1) + (hi + 1)
    uniq, label = np.unique(code, return_inverse=True)
    mass = np.bincount(label, weights=w)
    top = int(np.argmax(mass))
    top_lo, top_hi = divmod(int(uniq[top]), cand.xs.size + 1)
    interval = None if top_lo == 0 else (float(cand.xs[top_lo - 1]), float(cand.xs[top_hi - 1]))
    # θ̂ is the band's centre: the line's θ at mid-z moved by what the variant adds (Frame.centre_offset).
    a, c = beta[:, 0], beta[:, 1] + frame.centre_offset(beta)
    b = c - a * frame.z_mid_mm
    j = np.arange(cand.xs.size)[None, :]
    inside = (j >= lo[:, None]) & (j <= hi[:, None])
    ratio = feasible_ratio(counts)
    p_in = w @ inside
    membership = tuple(
        (float(x), float(p_in[i]), *(float(q) for q in weighted_quantile(ratio[:, i], w, np.array([0.05, 0.95]))))
        for i, x in enumerate(cand.xs))
    verdicts: tuple[tuple[float, str, float], ...] = ()
    if x_tolerance is not None:
        not_below = w @ (ratio >= x_fraction - x_tolerance)
        not_above = w @ (ratio <= x_fraction + x_tolerance)
        verdicts = tuple((float(x), verdict(float(p_in[i]), float(not_below[i]), float(not_above[i]), p_target),
                          float(p_in[i])) for i, x in enumerate(cand.xs))
    summary = Summary(
        n_trials=n_trials,
        slope=float(w @ a), slope_ci95=_ci(a, w),
        theta_mid=float(w @ c), theta_mid_ci95=_ci(c, w), z_mid_mm=frame.z_mid_mm,
        intercept=float(w @ b), intercept_ci95=_ci(b, w),
        x_interval_mm=interval, p_interval=float(mass[top]),
        floor=float(w @ (0.5 * expit(beta[:, 2]))),
        ess=particles.ess,
        x_membership=membership,
        x_verdicts=verdicts,
        x_tolerance=x_tolerance,
        variant=_variant(frame, beta, w),
    )
    zone = None if x_tolerance is None else (
        (ratio >= x_fraction - x_tolerance).astype(np.int64) + (ratio > x_fraction + x_tolerance))
    return Evaluated(summary, p, w, label.reshape(-1), inside, zone)
