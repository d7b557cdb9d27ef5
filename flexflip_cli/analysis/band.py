"""Maximum-likelihood band model of P(success | x, z, θ) fitted on every counted trial."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize, special, stats

from flexflip_cli.analysis.intervals import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION, percentile_ci95
from flexflip_cli.analysis.law import (
    NAN_PAIR, ConfigCounts, LawFit, count_configs, r2_about_line, x_interval_from_counts,
)
from flexflip_cli.errors import InputError

_P_EPS = 1e-12
_Z95 = float(stats.norm.ppf(0.975))


@dataclass(frozen=True)
class BandModel:
    """P = peak(x)·exp(−½((θ − a·(z − z0) − c)/w(x))²), peak logistic- and w log-polynomial in u.

    u = (x − x0_mm)/xs_mm; `peak_coef` and `log_width_coef` are polynomial coefficients in u,
    lowest order first; the width is in degrees.
    """

    slope_deg_per_mm: float
    centre_deg: float
    z0_mm: float
    x0_mm: float
    xs_mm: float
    peak_coef: tuple[float, ...]
    log_width_coef: tuple[float, ...]

    @property
    def intercept_deg(self) -> float:
        """Intercept b of θ = a z + b (deg)."""
        return self.centre_deg - self.slope_deg_per_mm * self.z0_mm

    def peak(self, x_mm: np.ndarray) -> np.ndarray:
        """Success probability on the centre line at x (0–1)."""
        u = (np.asarray(x_mm, dtype=float) - self.x0_mm) / self.xs_mm
        return special.expit(np.polynomial.polynomial.polyval(u, self.peak_coef))

    def width_deg(self, x_mm: np.ndarray) -> np.ndarray:
        """Band half-width (Gaussian σ in θ, deg) at x."""
        u = (np.asarray(x_mm, dtype=float) - self.x0_mm) / self.xs_mm
        return np.exp(np.polynomial.polynomial.polyval(u, self.log_width_coef))

    def probability(self, x_mm: np.ndarray, z_mm: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
        """Modelled success probability at (x, z, θ) (mm, mm, deg)."""
        r = (np.asarray(theta_deg, dtype=float) - self.slope_deg_per_mm * np.asarray(z_mm, float)
             - self.intercept_deg)
        return self.peak(x_mm) * np.exp(-0.5 * (r / self.width_deg(x_mm)) ** 2)


@dataclass(frozen=True)
class BandFit:
    """The band model's law (same keys as the threshold method) plus the fitted model."""

    law: LawFit
    model: BandModel
    covariance: np.ndarray
    neg_log_likelihood: float
    converged: bool

    def to_json(self) -> dict[str, object]:
        """`flexflip fit --method band --json` layout: the law keys plus the band's shape."""
        out = self.law.to_json()
        out["band"] = {
            "peak_coef": list(self.model.peak_coef),
            "log_width_coef": list(self.model.log_width_coef),
            "x0_mm": self.model.x0_mm, "xs_mm": self.model.xs_mm,
            "neg_log_likelihood": self.neg_log_likelihood, "converged": self.converged,
        }
        return out


@dataclass(frozen=True)
class _Design:
    """Per-configuration arrays in the model's centred coordinates."""

    u: np.ndarray
    zc: np.ndarray
    theta: np.ndarray
    n: np.ndarray
    k: np.ndarray
    degree: int

    def unpack(self, beta: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
        d = self.degree + 1
        return beta[0], beta[1], beta[2:2 + d], beta[2 + d:2 + 2 * d]

    def probability_and_jacobian(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P per configuration and ∂P/∂β (n_configs × n_params)."""
        a, c, pc, wc = self.unpack(beta)
        powers = self.u[:, None] ** np.arange(self.degree + 1)[None, :]
        g = special.expit(powers @ pc)
        inv_s2 = np.exp(-2.0 * (powers @ wc))
        r = self.theta - a * self.zc - c
        q = r * r * inv_s2
        p = g * np.exp(-0.5 * q)
        jac = np.column_stack([
            p * r * inv_s2 * self.zc,
            p * r * inv_s2,
            (p * (1.0 - g))[:, None] * powers,
            (p * q)[:, None] * powers,
        ])
        return p, jac

    def nll_and_grad(self, beta: np.ndarray) -> tuple[float, np.ndarray]:
        p, jac = self.probability_and_jacobian(beta)
        p = np.clip(p, _P_EPS, 1.0 - _P_EPS)
        nll = -float(np.sum(self.k * np.log(p) + (self.n - self.k) * np.log1p(-p)))
        dnll_dp = -(self.k / p - (self.n - self.k) / (1.0 - p))
        return nll, jac.T @ dnll_dp

    def fisher_information(self, beta: np.ndarray) -> np.ndarray:
        """Expected information Σ n·(∂P/∂β)(∂P/∂β)ᵀ / (P(1−P)) of the binomial likelihood."""
        p, jac = self.probability_and_jacobian(beta)
        p = np.clip(p, 1e-9, 1.0 - 1e-9)
        weight = self.n / (p * (1.0 - p))
        return jac.T @ (jac * weight[:, None])


def _starts(configs: ConfigCounts, design: _Design, z0: float) -> list[np.ndarray]:
    """Initial parameter vectors: lines through the successes and through the best configurations."""
    d = design.degree + 1
    rate = configs.rate
    starts = []
    for weights in (configs.k.astype(float), np.where(rate >= 0.5 * rate.max(), configs.n, 0.0)):
        if weights.sum() <= 0 or np.ptp(design.zc[weights > 0]) == 0:
            continue
        a, c = np.polynomial.polynomial.polyfit(design.zc, design.theta, 1, w=np.sqrt(weights))[::-1]
        resid = design.theta - a * design.zc - c
        sd = math.sqrt(max(float(np.average(resid ** 2, weights=weights)), 0.25))
        peak = min(max(float(rate.max()), 0.05), 0.95)
        for width in (sd, 0.5 * sd):
            beta = np.zeros(2 + 2 * d)
            beta[:2] = (a, c)
            beta[2] = special.logit(peak)
            beta[2 + d] = math.log(width)
            starts.append(beta)
    if not starts:
        raise InputError("no successes spread over z: the band model has nothing to fit")
    return starts


def _wald_ci(estimate: float, variance: float) -> tuple[float, float]:
    if not (math.isfinite(variance) and variance >= 0):
        return NAN_PAIR
    half = _Z95 * math.sqrt(variance)
    return estimate - half, estimate + half


def band_fit(df: pd.DataFrame, threshold: float = DEFAULT_THRESHOLD,
             x_fraction: float = DEFAULT_X_FRACTION, *, n_draws: int = 1000,
             seed: int = 0) -> BandFit:
    """Fit the band model by maximum likelihood; Wald 95 % CIs from the Fisher information.

    The x interval applies the threshold method's rule to the model's predicted feasible
    configurations (P ≥ threshold on the tested cells); its CI comes from parameter draws.
    """
    configs = count_configs(df)
    grid_x = configs.grid_x_mm
    degree = min(2, grid_x.size - 1)
    x0 = float(grid_x.mean())
    xs = float(max(np.ptp(grid_x) / 2.0, 1.0))
    z0 = float(np.average(configs.z_mm, weights=configs.n))
    design = _Design(u=(configs.x_mm - x0) / xs, zc=configs.z_mm - z0, theta=configs.theta_deg,
                     n=configs.n.astype(float), k=configs.k.astype(float), degree=degree)
    best = None
    for start in _starts(configs, design, z0):
        res = optimize.minimize(design.nll_and_grad, start, jac=True, method="BFGS",
                                options={"gtol": 1e-6, "maxiter": 2000})
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    beta = best.x
    info = design.fisher_information(beta)
    cov = np.linalg.pinv(info, hermitian=True)
    a, c, pc, wc = design.unpack(beta)
    model = BandModel(float(a), float(c), z0, x0, xs, tuple(map(float, pc)), tuple(map(float, wc)))
    var_b = cov[1, 1] + z0 * z0 * cov[0, 0] - 2.0 * z0 * cov[0, 1]

    def counts_per_x(p: np.ndarray) -> np.ndarray:
        x_index = np.searchsorted(grid_x, configs.x_mm)
        onehot = np.zeros((configs.x_mm.size, grid_x.size))
        onehot[np.arange(configs.x_mm.size), x_index] = 1.0
        return (p >= threshold).astype(float) @ onehot

    p_hat = model.probability(configs.x_mm, configs.z_mm, configs.theta_deg)
    per_x = counts_per_x(p_hat)
    lo, hi = x_interval_from_counts(per_x, x_fraction)
    x_interval = (float(grid_x[lo]), float(grid_x[hi])) if lo >= 0 else NAN_PAIR
    x_ci = (NAN_PAIR, NAN_PAIR)
    if n_draws > 0 and np.all(np.isfinite(cov)):
        rng = np.random.default_rng(seed)
        draws = rng.multivariate_normal(beta, cov, size=n_draws, method="eigh")
        p_draws = np.stack([design.probability_and_jacobian(b)[0] for b in draws])
        lo_d, hi_d = x_interval_from_counts(counts_per_x(p_draws), x_fraction)
        x_ci = (percentile_ci95(np.where(lo_d >= 0, grid_x[np.clip(lo_d, 0, None)], np.nan)),
                percentile_ci95(np.where(hi_d >= 0, grid_x[np.clip(hi_d, 0, None)], np.nan)))
    observed_feasible = configs.rate >= threshold
    r2, resid_sd = r2_about_line(configs.z_mm[observed_feasible],
                                 configs.theta_deg[observed_feasible],
                                 model.slope_deg_per_mm, model.intercept_deg)
    law = LawFit(
        method="band",
        n_trials=int(configs.n.sum()),
        n_configs=int(configs.n.size),
        n_feasible=int((p_hat >= threshold).sum()),
        threshold=float(threshold),
        x_fraction=float(x_fraction),
        slope_deg_per_mm=model.slope_deg_per_mm,
        intercept_deg=model.intercept_deg,
        r2=r2,
        slope_ci95=_wald_ci(model.slope_deg_per_mm, float(cov[0, 0])),
        intercept_ci95=_wald_ci(model.intercept_deg, float(var_b)),
        x_interval_mm=x_interval,
        x_interval_ci95_mm=x_ci,
        feasible_per_x=tuple((float(x), int(n)) for x, n in zip(grid_x, per_x)),
        z_range_mm=(float(configs.z_mm.min()), float(configs.z_mm.max())),
        theta_range_deg=(float(configs.theta_deg.min()), float(configs.theta_deg.max())),
        residual_sd_deg=resid_sd,
    )
    # BFGS often stops with "precision loss" at a true optimum; a small gradient is what counts.
    converged = bool(best.success) or float(np.max(np.abs(best.jac))) < 1e-2
    return BandFit(law=law, model=model, covariance=cov, neg_log_likelihood=float(best.fun),
                   converged=converged)
