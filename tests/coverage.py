"""The coverage study: fit planted data sets and count how often 95 % intervals hold the truth.

Shared by the fast test (tests/test_coverage.py) and the full benchmark
(tests/benchmarks/bench_coverage.py). The truths come from tests/planted.py, a generator written
apart from the fitter.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.analysis.threshold import threshold_fit
from tests.planted import FAMILIES, MODEL_HOLDS, draw_truth


def _covers(ci: tuple[float, float], value: float) -> float:
    if not all(math.isfinite(v) for v in (*ci, value)):
        return math.nan
    return float(ci[0] <= value <= ci[1])


def _width(ci: tuple[float, float]) -> float:
    return ci[1] - ci[0] if all(math.isfinite(v) for v in ci) else math.nan


def one_data_set(family: str, seed: int, n_draws: int) -> dict[str, float]:
    """Fit one planted data set of a family; coverage indicators and widths."""
    rng = np.random.default_rng([zlib.crc32(family.encode()), seed])
    truth = draw_truth(family, rng)
    configs = count_configs(truth.trials(rng))
    band = band_fit(configs, n_draws=n_draws, seed=seed)
    thr = threshold_fit(configs, n_boot=n_draws, seed=seed, band=band)
    z_mid = band.law.z_mid_mm
    true_mid = truth.slope * z_mid + truth.intercept
    rule_slope, rule_intercept = truth.rule_line()
    rule_mid = rule_slope * z_mid + rule_intercept
    law = band.law
    return {
        "family": family, "seed": seed,
        "band_slope": _covers(law.slope_ci95, truth.slope),
        "band_intercept": _covers(law.intercept_ci95, truth.intercept),
        "band_mid": _covers(law.theta_mid_ci95, true_mid),
        "band_slope_width": _width(law.slope_ci95),
        "band_mid_width": _width(law.theta_mid_ci95),
        "band_slope_error": law.slope_deg_per_mm - truth.slope,
        "band_x_match": float(law.x_interval_mm == truth.rule_x_interval()),
        "thr_slope": _covers(thr.slope_ci95, rule_slope),
        "thr_intercept": _covers(thr.intercept_ci95, rule_intercept),
        "thr_mid": _covers(thr.theta_mid_ci95, rule_mid),
        "thr_contains_estimate": _covers(thr.slope_ci95, thr.slope_deg_per_mm),
        "thr_null": float(not math.isfinite(thr.slope_ci95[0])),
        "thr_slope_width": _width(thr.slope_ci95),
        "thr_x_match": float(thr.x_interval_mm == truth.rule_x_interval()),
        "floor_identified": float(band.floor_identified),
    }


def study(families: tuple[str, ...] = FAMILIES, n_sets: int = 50, n_draws: int = 200,
          first_seed: int = 0) -> pd.DataFrame:
    """One row per data set."""
    return pd.DataFrame([one_data_set(f, s, n_draws) for f in families
                         for s in range(first_seed, first_seed + n_sets)])


def summary(rows: pd.DataFrame) -> pd.DataFrame:
    """Family × coverage (mean of indicators, NaN-skipping) and mean widths."""
    cols = ["band_slope", "band_intercept", "band_mid", "band_slope_width", "band_mid_width",
            "band_x_match", "thr_slope", "thr_intercept", "thr_mid", "thr_contains_estimate",
            "thr_null", "thr_slope_width", "thr_x_match"]
    out = rows.groupby("family", sort=False)[cols].mean()
    out.insert(0, "n", rows.groupby("family", sort=False).size())
    out.insert(1, "model_holds", [MODEL_HOLDS[f] for f in out.index])
    return out
