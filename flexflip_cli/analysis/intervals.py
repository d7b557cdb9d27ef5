"""Interval helpers shared by the fitting methods: Wilson per configuration, percentiles."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import special

from flexflip_cli.analysis.law import NAN_PAIR, count_configs


def wilson_intervals(k: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score 95 % intervals (0–1) for k successes in n trials, element by element: the
    formula of `scipy.stats.binomtest(k, n).proportion_ci(method="wilson")` (Newcombe 1998, no
    continuity correction; 0 and 1 at k = 0 and k = n), without a test per configuration (which
    also computes the test's exact p-value). NaN where n ≤ 0."""
    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    z = special.ndtri(0.975)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = k / n
        denom = 2 * (n + z**2)
        centre = (2 * n * p + z**2) / denom
        delta = z / denom * np.sqrt(4 * n * p * (1 - p) + z**2)
    lo = np.where(k == 0, 0.0, centre - delta)
    hi = np.where(k == n, 1.0, centre + delta)
    bad = ~(n > 0)
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def wilson_interval(k: int, n: int) -> tuple[float, float]:
    """Wilson score 95 % interval (0–1) for k successes in n trials."""
    if n <= 0:
        return NAN_PAIR
    lo, hi = wilson_intervals(np.array([k]), np.array([n]))
    return float(lo[0]), float(hi[0])


def config_rates(df: pd.DataFrame) -> pd.DataFrame:
    """Per-configuration table: x_mm, z_mm, theta_deg, trials, successes, rate, wilson_low/high."""
    configs = count_configs(df)
    lo, hi = wilson_intervals(configs.k, configs.n)
    return pd.DataFrame({
        "x_mm": configs.x_mm, "z_mm": configs.z_mm, "theta_deg": configs.theta_deg,
        "trials": configs.n, "successes": configs.k, "rate": configs.rate,
        "wilson_low": lo, "wilson_high": hi,
    })


def percentile_ci95(values: np.ndarray) -> tuple[float, float]:
    """2.5 and 97.5 percentiles of the finite replicates; NaN if fewer than half are finite."""
    finite = values[np.isfinite(values)]
    if finite.size == 0 or finite.size < values.size / 2:
        return NAN_PAIR
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return float(lo), float(hi)


def end_frequency(values: np.ndarray, grid_x: np.ndarray) -> tuple[tuple[float, float], ...]:
    """Share of replicates whose end point is each grid x (NaN replicates count as none)."""
    total = max(values.size, 1)
    return tuple((float(x), float(np.sum(values == x)) / total) for x in grid_x)
