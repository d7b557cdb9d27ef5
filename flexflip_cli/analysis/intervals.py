"""Wilson intervals per configuration, the paper's threshold fit, and its trial bootstrap."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION  # noqa: F401 - re-exported
from flexflip_cli.analysis.law import (
    NAN_PAIR, ConfigCounts, LawFit, count_configs, r2_about_line, x_interval_from_counts,
)
from flexflip_cli.errors import InputError

DEFAULT_N_BOOT = 1000


def wilson_interval(k: int, n: int) -> tuple[float, float]:
    """Wilson score 95 % interval (0–1) for k successes in n trials."""
    if n <= 0:
        return NAN_PAIR
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def config_rates(df: pd.DataFrame) -> pd.DataFrame:
    """Per-configuration table: x_mm, z_mm, theta_deg, trials, successes, rate, wilson_low/high."""
    configs = count_configs(df)
    cis = [wilson_interval(k, n) for k, n in zip(configs.k, configs.n)]
    return pd.DataFrame({
        "x_mm": configs.x_mm, "z_mm": configs.z_mm, "theta_deg": configs.theta_deg,
        "trials": configs.n, "successes": configs.k, "rate": configs.rate,
        "wilson_low": [lo for lo, _ in cis], "wilson_high": [hi for _, hi in cis],
    })


@dataclass(frozen=True)
class ThresholdReplicates:
    """Bootstrap replicates of the threshold fit (NaN where a replicate is degenerate)."""

    slope_deg_per_mm: np.ndarray
    intercept_deg: np.ndarray
    x_low_mm: np.ndarray
    x_high_mm: np.ndarray


def _feasible_counts_per_x(feasible: np.ndarray, configs: ConfigCounts) -> np.ndarray:
    """(…, n_configs) feasibility → (…, n_x) number of feasible configurations per grid x."""
    x_index = np.searchsorted(configs.grid_x_mm, configs.x_mm)
    onehot = np.zeros((configs.x_mm.size, configs.grid_x_mm.size))
    onehot[np.arange(configs.x_mm.size), x_index] = 1.0
    return feasible.astype(float) @ onehot


def bootstrap_threshold(configs: ConfigCounts, threshold: float, x_fraction: float,
                        n_boot: int, seed: int) -> ThresholdReplicates:
    """Refit on trials resampled with replacement within each configuration, vectorised."""
    rng = np.random.default_rng(seed)
    # Drawing n trials with replacement from a configuration's n Bernoulli outcomes gives a
    # success count k* ~ Binomial(n, k/n): the trial bootstrap without materialising trials.
    k_star = rng.binomial(configs.n[None, :], configs.rate[None, :],
                          size=(n_boot, configs.n.size))
    feasible = (k_star / configs.n[None, :]) >= threshold
    w = feasible.astype(float)
    z, t = configs.z_mm[None, :], configs.theta_deg[None, :]
    sw = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        z_mean = (w * z).sum(axis=1) / sw
        t_mean = (w * t).sum(axis=1) / sw
        dz = z - z_mean[:, None]
        szz = (w * dz ** 2).sum(axis=1)
        szt = (w * dz * (t - t_mean[:, None])).sum(axis=1)
        slope = np.where((sw >= 2) & (szz > 0), szt / szz, np.nan)
    intercept = t_mean - slope * z_mean
    lo, hi = x_interval_from_counts(_feasible_counts_per_x(feasible, configs), x_fraction)
    grid = configs.grid_x_mm
    x_low = np.where(lo >= 0, grid[np.clip(lo, 0, None)], np.nan)
    x_high = np.where(hi >= 0, grid[np.clip(hi, 0, None)], np.nan)
    return ThresholdReplicates(slope, intercept, x_low, x_high)


def percentile_ci95(values: np.ndarray) -> tuple[float, float]:
    """2.5 and 97.5 percentiles of the finite replicates; NaN if fewer than half are finite."""
    finite = values[np.isfinite(values)]
    if finite.size == 0 or finite.size < values.size / 2:
        return NAN_PAIR
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return float(lo), float(hi)


def threshold_fit(df: pd.DataFrame, threshold: float = DEFAULT_THRESHOLD,
                  x_fraction: float = DEFAULT_X_FRACTION, *, n_boot: int = DEFAULT_N_BOOT,
                  seed: int = 0) -> LawFit:
    """The paper's fit: feasible = rate ≥ threshold, OLS θ on z, widest-x run; bootstrap CIs."""
    if not 0.0 < threshold <= 1.0:
        raise InputError(f"threshold must be in (0, 1], got {threshold}")
    if not 0.0 < x_fraction <= 1.0:
        raise InputError(f"x fraction must be in (0, 1], got {x_fraction}")
    configs = count_configs(df)
    feasible = configs.rate >= threshold
    z_f, t_f = configs.z_mm[feasible], configs.theta_deg[feasible]
    if feasible.sum() < 2 or np.ptp(z_f) == 0:
        raise InputError(f"{int(feasible.sum())} feasible configuration(s) at rate ≥ {threshold}"
                         " span too little z to fit a line")
    line = stats.linregress(z_f, t_f)
    r2, resid_sd = r2_about_line(z_f, t_f, float(line.slope), float(line.intercept))
    per_x = _feasible_counts_per_x(feasible, configs)
    lo, hi = x_interval_from_counts(per_x, x_fraction)
    grid = configs.grid_x_mm
    slope_ci, intercept_ci = NAN_PAIR, NAN_PAIR
    x_ci = (NAN_PAIR, NAN_PAIR)
    if n_boot > 0:
        reps = bootstrap_threshold(configs, threshold, x_fraction, n_boot, seed)
        slope_ci = percentile_ci95(reps.slope_deg_per_mm)
        intercept_ci = percentile_ci95(reps.intercept_deg)
        x_ci = (percentile_ci95(reps.x_low_mm), percentile_ci95(reps.x_high_mm))
    return LawFit(
        method="threshold",
        n_trials=int(configs.n.sum()),
        n_configs=int(configs.n.size),
        n_feasible=int(feasible.sum()),
        threshold=float(threshold),
        x_fraction=float(x_fraction),
        slope_deg_per_mm=float(line.slope),
        intercept_deg=float(line.intercept),
        r2=r2,
        slope_ci95=slope_ci,
        intercept_ci95=intercept_ci,
        x_interval_mm=(float(grid[lo]), float(grid[hi])),
        x_interval_ci95_mm=x_ci,
        feasible_per_x=tuple((float(x), int(c)) for x, c in zip(grid, per_x)),
        z_range_mm=(float(configs.z_mm.min()), float(configs.z_mm.max())),
        theta_range_deg=(float(configs.theta_deg.min()), float(configs.theta_deg.max())),
        residual_sd_deg=resid_sd,
    )

