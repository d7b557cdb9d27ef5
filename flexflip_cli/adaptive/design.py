"""The design step: what the posterior says about the targets, and which configurations to run next.

Targets: the slope a (deg/mm), θ̂ at mid-z (deg) and the x interval: the contiguous run of grid x
around the best whose feasible-cell count stays ≥ x_fraction × the best, counted over the whole
candidate grid from the model's success probabilities. By default (x rule `grid`) a cell counts
as the probability that the full grid's threshold method finds it feasible, P(Binomial(R, p) ≥
⌈threshold·R⌉) with R the grid's repeats: the count the full grid expects, so the interval is
the one the full grid most likely reports. With x rule `rates` a cell counts when p ≥ threshold.

Each candidate's score is the mutual information between its next Bernoulli outcome and each
target, I(y; T) = H(E[p]) − Σ_k P(T = k) H(E[p | T = k]), computed exactly from the particles
with T discretised (posterior quantile bins for the continuous targets, the interval itself for
the x interval), weighted by how far each target is from its goal. A batch is picked greedily,
each pick damping the scores of its (z, θ) neighbours at the same x (near-duplicates tell little
more), and is run in serpentine order (least arm travel). A trial at another x is no near-duplicate:
it measures that x's peak and width, which the x interval compares, and damping across x starved
the best x (the count every other x is measured against) of trials.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import betainc
from scipy.stats import qmc

from flexflip_cli.adaptive.posterior import Frame, Particles, weighted_quantile
from flexflip_cli.adaptive.text import TARGETS
from flexflip_cli.analysis.xrule import x_interval_from_counts

_BINS = 6
_DUPLICATE_DAMPING = 0.6  # a configuration picked again keeps 40 % of its score


@dataclass(frozen=True)
class Candidates:
    """The grid's configurations (row i = config index i) and their grid indices."""

    xs: np.ndarray
    zs: np.ndarray
    thetas: np.ndarray
    configs: np.ndarray
    index: np.ndarray  # (n, 3) integer grid indices (ix, iz, iθ)
    repeats: int = 5   # trials per configuration of the full grid (the `grid` x rule's R)

    @classmethod
    def from_axes(cls, xs: np.ndarray, zs: np.ndarray, thetas: np.ndarray, repeats: int = 5) -> Candidates:
        xs, zs, thetas = (np.asarray(v, float) for v in (xs, zs, thetas))
        idx = np.stack(np.meshgrid(np.arange(xs.size), np.arange(zs.size), np.arange(thetas.size),
                                   indexing="ij"), axis=-1).reshape(-1, 3)
        configs = np.column_stack([xs[idx[:, 0]], zs[idx[:, 1]], thetas[idx[:, 2]]])
        return cls(xs, zs, thetas, configs, idx, int(repeats))

    @property
    def frame(self) -> Frame:
        return Frame.from_axes(self.xs, self.zs, self.thetas)

    def __len__(self) -> int:
        return self.configs.shape[0]


X_RULES = ("grid", "rates")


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

    def undecided_x(self, p_target: float) -> list[tuple[float, float]]:
        """The grid x whose membership is not yet decided either way at p_target: (x mm, P(in))."""
        return [(x, p) for x, p, _, _ in self.x_membership if 1.0 - p_target < p < p_target]

    @property
    def slope_half_width(self) -> float:
        return 0.5 * (self.slope_ci95[1] - self.slope_ci95[0])

    @property
    def theta_half_width(self) -> float:
        return 0.5 * (self.theta_mid_ci95[1] - self.theta_mid_ci95[0])

    def to_json(self) -> dict[str, object]:
        return {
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


@dataclass(frozen=True)
class Analysis:
    """The posterior evaluated on the candidates, with the discretised targets."""

    summary: Summary
    p: np.ndarray             # (m, n_candidates)
    labels: dict[str, np.ndarray]
    weight: np.ndarray        # (m,) the particles' weights, matching p


def _ci(values: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    lo, hi = weighted_quantile(values, w, np.array([0.025, 0.975]))
    return float(lo), float(hi)


def _quantile_bins(values: np.ndarray, w: np.ndarray, k: int) -> np.ndarray:
    edges = weighted_quantile(values, w, np.linspace(0, 1, k + 1)[1:-1])
    return np.searchsorted(edges, values)


def analyse(particles: Particles, cand: Candidates, n_trials: int, threshold: float, x_fraction: float,
            x_rule: str = "grid") -> Analysis:
    """Posterior summary of the targets and the particles' predictions at every candidate
    (the x interval counted by `x_rule`, one of X_RULES)."""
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
    a, c = beta[:, 0], beta[:, 1]
    b = c - a * frame.z_mid_mm
    inside = (np.arange(cand.xs.size)[None, :] >= lo[:, None]) & (np.arange(cand.xs.size)[None, :] <= hi[:, None])
    ratio = feasible_ratio(counts)
    membership = tuple(
        (float(x), float(w @ inside[:, j]), *(float(q) for q in weighted_quantile(ratio[:, j], w, np.array([0.05, 0.95]))))
        for j, x in enumerate(cand.xs))
    summary = Summary(
        n_trials=n_trials,
        slope=float(w @ a), slope_ci95=_ci(a, w),
        theta_mid=float(w @ c), theta_mid_ci95=_ci(c, w), z_mid_mm=frame.z_mid_mm,
        intercept=float(w @ b), intercept_ci95=_ci(b, w),
        x_interval_mm=interval, p_interval=float(mass[top]),
        floor=float(w @ (0.5 / (1.0 + np.exp(-beta[:, 2])))),
        ess=particles.ess,
        x_membership=membership,
    )
    labels = {"slope": _quantile_bins(a, w, _BINS), "theta": _quantile_bins(c, w, _BINS), "interval": label.reshape(-1)}
    return Analysis(summary, p, labels, w)


def _entropy(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-6, 1.0 - 1e-6)
    return -(p * np.log(p) + (1.0 - p) * np.log1p(-p))


def mutual_information(p: np.ndarray, w: np.ndarray, label: np.ndarray, h_mean: np.ndarray | None = None) -> np.ndarray:
    """I(y; T) in nats at each candidate, for particles (m, n) with weights w and target labels.

    h_mean, H(E[p]) per candidate, may be passed in when it is shared by several targets.
    """
    k = int(label.max()) + 1
    w = w.astype(p.dtype)
    onehot = np.zeros((p.shape[0], k), dtype=p.dtype)
    onehot[np.arange(p.shape[0]), label] = w
    mass = onehot.sum(axis=0)
    keep = mass > 0
    p_k = (onehot[:, keep].T @ p) / mass[keep, None]
    if h_mean is None:
        h_mean = _entropy(w @ p)
    return h_mean - mass[keep] @ _entropy(p_k)


def target_weights(s: Summary, target_slope: float, target_theta: float, target_p: float,
                   targets: tuple[str, ...] = TARGETS) -> dict[str, float]:
    """How much each asked-for target still needs: its shortfall relative to the goal (small once met).

    Keys are the analysis' label names (`interval` for the x interval); targets not asked for are left out.
    """
    def need(ratio: float) -> float:
        return float(np.clip(ratio, 0.0, 3.0)) if ratio > 1.0 else 0.1

    out = {
        "slope": need(s.slope_half_width / target_slope),
        "theta": need(s.theta_half_width / target_theta),
        "interval": need((1.0 - s.p_interval) / max(1.0 - target_p, 1e-6)),
    }
    return {k: v for k, v in out.items() if ("x" if k == "interval" else k) in targets}


def score(analysis: Analysis, weights: dict[str, float]) -> np.ndarray:
    """Expected information gain about the targets at every candidate (nats, weighted)."""
    w = analysis.weight
    # One pass over the (particles × candidates) array for every target's conditional means.
    p = analysis.p
    names = list(weights)
    blocks, sizes = [], []
    for name in names:
        label = analysis.labels[name]
        k = int(label.max()) + 1
        onehot = np.zeros((p.shape[0], k), dtype=p.dtype)
        onehot[np.arange(p.shape[0]), label] = w
        blocks.append(onehot)
        sizes.append(k)
    stacked = np.concatenate([np.asarray(w, p.dtype)[:, None]] + blocks, axis=1)
    sums = stacked.T @ p
    mass = stacked.sum(axis=0)
    h_mean = _entropy(sums[0] / mass[0])
    total = np.zeros(p.shape[1])
    start = 1
    for name, k in zip(names, sizes):
        m = mass[start:start + k]
        keep = m > 0
        p_k = sums[start:start + k][keep] / m[keep, None]
        total += weights[name] * (h_mean - (m[keep] / mass[0]) @ _entropy(p_k))
        start += k
    return total


def greedy_batch(scores: np.ndarray, cand: Candidates, size: int) -> list[int]:
    """Pick `size` candidates greedily; each pick damps its (z, θ) neighbours at the same x
    (grid-step distance 1: 39 %) and leaves the other x alone."""
    s = scores.astype(float).copy()
    ix = cand.index[:, 0]
    zt = cand.index[:, 1:].astype(float)
    picks: list[int] = []
    for _ in range(size):
        i = int(np.argmax(s))
        picks.append(i)
        same_x = ix == ix[i]
        d2 = np.sum((zt[same_x] - zt[i]) ** 2, axis=1)
        s[same_x] *= 1.0 - _DUPLICATE_DAMPING * np.exp(-0.5 * d2)
    return picks


def space_filling(cand: Candidates, size: int, rng: np.random.Generator) -> list[int]:
    """A Latin hypercube over the grid's index space: every x, z and θ stratum is visited."""
    u = qmc.LatinHypercube(d=3, seed=rng).random(size)
    n = np.array([cand.xs.size, cand.zs.size, cand.thetas.size])
    ijk = np.minimum((u * n).astype(int), n - 1)
    return [int((i * n[1] + j) * n[2] + k) for i, j, k in ijk]


def serpentine(picks: list[int], cand: Candidates) -> list[int]:
    """Order configurations boustrophedon over x, z, θ so consecutive ones are neighbours."""
    ix, iz, it = (cand.index[picks, k] for k in range(3))
    z_key = np.where(ix % 2 == 0, iz, -iz)
    row = ix * cand.zs.size + np.where(ix % 2 == 0, iz, cand.zs.size - 1 - iz)
    t_key = np.where(row % 2 == 0, it, -it)
    order = np.lexsort((t_key, z_key, ix))
    return [picks[i] for i in order]


def travel_mm(picks: list[int], cand: Candidates) -> float:
    """Summed straight-line distance between consecutive configurations (mm, θ in deg as mm)."""
    if len(picks) < 2:
        return 0.0
    c = cand.configs[picks]
    return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))


def met(law: dict, target_slope: float, target_theta: float, target_p: float,
        targets: tuple[str, ...] = TARGETS) -> bool:
    """Every asked-for target reached by one posterior summary (`Summary.to_json()`): half-widths
    at their goals, the x interval settled; the law must exist whatever was asked."""
    ok = {
        "slope": law["slope_half_width"] <= target_slope,
        "theta": law["theta_half_width"] <= target_theta,
        "x": law["x_interval_mm"] is not None and law["p_interval"] >= target_p,
    }
    return math.isfinite(law["slope_deg_per_mm"]) and all(ok[t] for t in targets)


def stop_rule(law: dict, previous: dict | None, target_slope: float, target_theta: float, target_p: float,
              targets: tuple[str, ...] = TARGETS) -> bool:
    """Stop when two consecutive posteriors (one batch apart) both reach the targets, and agree on
    the x interval when it is asked for. One posterior that happens to be narrow — few trials, or
    the moment optional stopping would pick — is not enough."""
    if previous is None or not met(law, target_slope, target_theta, target_p, targets):
        return False
    if not met(previous, target_slope, target_theta, target_p, targets):
        return False
    return "x" not in targets or list(previous["x_interval_mm"]) == list(law["x_interval_mm"])


def no_band(law: dict, previous: dict | None, target_p: float) -> bool:
    """Two consecutive posteriors (one batch apart) both give P ≥ target_p that no configuration of
    the grid reaches the threshold: the band lies outside the grid, or peaks below the threshold.
    Neither the x interval nor a law of feasible configurations can come from more of these trials."""
    return previous is not None and all(
        s["x_interval_mm"] is None and s["p_interval"] >= target_p for s in (law, previous))
