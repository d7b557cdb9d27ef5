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


def format_fit(fit: LawFit) -> str:
    """A readable summary: the law with its intervals, the x interval, feasible count per x."""
    lo, hi = fit.slope_ci95
    blo, bhi = fit.intercept_ci95
    lines = [
        f"method   {fit.method}: trials {fit.n_trials}, configurations {fit.n_configs}, "
        f"feasible {fit.n_feasible} (rate ≥ {fit.threshold:g})",
        f"law      θ̂ = {fit.slope_deg_per_mm:+.3f} z {fit.intercept_deg:+.2f}   (deg, mm; R² {fit.r2:.3f}, "
        f"residual sd {fit.residual_sd_deg:.2f}°)",
        f"95 %     slope [{lo:+.3f}, {hi:+.3f}]   intercept [{blo:.2f}, {bhi:.2f}]",
    ]
    x_lo, x_hi = fit.x_interval_mm
    inside = (lambda x: x_lo <= x <= x_hi) if x_lo == x_lo else (lambda x: False)
    if x_lo == x_lo:
        lines.append(f"x        {x_lo:g} ≤ x ≤ {x_hi:g} mm   (feasible count ≥ {fit.x_fraction:g} × the best)")
    else:
        lines.append("x        no interval (no feasible configuration)")
    lines += ["", "   x (mm)  feasible (z, θ)"]
    best = max((c for _, c in fit.feasible_per_x), default=0) or 1
    for x, c in fit.feasible_per_x:
        lines.append(f"   {x:6g}  {c:4d}  {'█' * round(30 * c / best):<30} {'◀' if inside(x) else ''}")
    return "\n".join(lines)
