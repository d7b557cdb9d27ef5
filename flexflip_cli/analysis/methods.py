"""Choose a fitting method by name: the paper's threshold fit or the band model."""

from __future__ import annotations

import pandas as pd

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.intervals import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION, threshold_fit
from flexflip_cli.analysis.law import LawFit
from flexflip_cli.errors import InputError

METHODS: tuple[str, ...] = ("threshold", "band")


def fit_law(df: pd.DataFrame, method: str = "threshold", threshold: float = DEFAULT_THRESHOLD,
            x_fraction: float = DEFAULT_X_FRACTION, *, n_boot: int = 1000,
            seed: int = 0) -> LawFit:
    """The z–θ law and x interval by `method`; n_boot bootstrap replicates / parameter draws."""
    if method == "threshold":
        return threshold_fit(df, threshold, x_fraction, n_boot=n_boot, seed=seed)
    if method == "band":
        return band_fit(df, threshold, x_fraction, n_draws=n_boot, seed=seed).law
    raise InputError(f"unknown fit method {method!r}; choose one of {', '.join(METHODS)}")
