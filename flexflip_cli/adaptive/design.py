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
from scipy.stats import qmc

from flexflip_cli.adaptive.text import TARGETS
from flexflip_cli.model.band import weighted_quantile
# The band model's summary (law, x interval, verdicts) lives with the model: `fit` reports it too.
from flexflip_cli.model.summary import (  # noqa: F401  (re-exported for the planner and tests)
    X_RULES, Candidates, Summary, evaluate, feasible_counts, feasible_ratio, x_intervals,
)

_BINS = 6
_DUPLICATE_DAMPING = 0.6  # a configuration picked again keeps 40 % of its score


@dataclass(frozen=True)
class Analysis:
    """The posterior evaluated on the candidates, with the discretised targets."""

    summary: Summary
    p: np.ndarray             # (m, n_candidates)
    labels: dict[str, np.ndarray]
    weight: np.ndarray        # (m,) the particles' weights, matching p


def _quantile_bins(values: np.ndarray, w: np.ndarray, k: int) -> np.ndarray:
    edges = weighted_quantile(values, w, np.linspace(0, 1, k + 1)[1:-1])
    return np.searchsorted(edges, values)


def analyse(particles, cand: Candidates, n_trials: int, threshold: float, x_fraction: float,
            x_rule: str = "grid", x_tolerance: float | None = None, p_target: float = 0.9) -> Analysis:
    """Posterior summary of the targets and the particles' predictions at every candidate
    (the x interval counted by `x_rule`, one of X_RULES).

    With `x_tolerance` (verdicts) the x interval's target is the membership of the x still
    `undecided`: an x at the cut is decided, and trials go to the x that more trials can decide.
    """
    ev = evaluate(particles, cand, n_trials, threshold, x_fraction, x_rule, x_tolerance, p_target)
    beta, w = particles.trimmed().beta, ev.weight
    interval = ev.interval_label
    if x_tolerance is not None:
        # Where each undecided x's count/best lies: below the indifference zone, in it or above.
        open_x = [i for i, (_, v, _) in enumerate(ev.summary.x_verdicts) if v == "undecided"]
        code = ev.zone[:, open_x] @ (3 ** np.arange(len(open_x), dtype=np.int64))
        interval = np.unique(code, return_inverse=True)[1].reshape(-1)
    labels = {"slope": _quantile_bins(beta[:, 0], w, _BINS), "theta": _quantile_bins(beta[:, 1], w, _BINS),
              "interval": interval}
    return Analysis(ev.summary, ev.p, labels, w)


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

    if s.x_tolerance is not None:  # verdicts: what is left is the share of x still undecided
        open_x = sum(v == "undecided" for _, v, _ in s.x_verdicts)
        x_need = 0.1 if open_x == 0 else need(1.0 + 2.0 * open_x / max(len(s.x_verdicts), 1))
    else:
        x_need = need((1.0 - s.p_interval) / max(1.0 - target_p, 1e-6))
    out = {
        "slope": need(s.slope_half_width / target_slope),
        "theta": need(s.theta_half_width / target_theta),
        "interval": x_need,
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
    at their goals, the x interval settled — with verdicts, every x `in`, `out` or `at the cut` and
    some x `in` — ; the law must exist whatever was asked."""
    if "x_verdicts" in law:
        verdicts = [v["verdict"] for v in law["x_verdicts"]]
        x_ok = "in" in verdicts and "undecided" not in verdicts
    else:
        x_ok = law["x_interval_mm"] is not None and law["p_interval"] >= target_p
    ok = {
        "slope": law["slope_half_width"] <= target_slope,
        "theta": law["theta_half_width"] <= target_theta,
        "x": x_ok,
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
    if "x" not in targets:
        return True
    if "x_verdicts" in law and "x_verdicts" in previous:
        return [v["verdict"] for v in previous["x_verdicts"]] == [v["verdict"] for v in law["x_verdicts"]]
    return list(previous["x_interval_mm"]) == list(law["x_interval_mm"])


def no_band(law: dict, previous: dict | None, target_p: float) -> bool:
    """Two consecutive posteriors (one batch apart) both give P ≥ target_p that no configuration of
    the grid reaches the threshold: the band lies outside the grid, or peaks below the threshold.
    Neither the x interval nor a law of feasible configurations can come from more of these trials."""
    return previous is not None and all(
        s["x_interval_mm"] is None and s["p_interval"] >= target_p for s in (law, previous))
