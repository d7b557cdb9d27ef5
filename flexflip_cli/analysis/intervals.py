"""Interval helpers shared by the fitting methods: Wilson per configuration, percentiles."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from flexflip_cli.analysis.law import NAN_PAIR, count_configs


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
