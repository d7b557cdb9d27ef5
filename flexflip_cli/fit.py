"""The paper's analysis: success rates per configuration, the affine z–θ law, the x interval.

1. rate per (x, z, θ) over trials whose outcome is success or failure (faults say nothing);
2. feasible = rate ≥ threshold (0.6, the paper's 3 of 5);
3. θ̂ = a·z + b by ordinary least squares of θ on z over the feasible configurations;
4. the x interval: the contiguous run of grid x values around the best x (most feasible (z, θ)
   cells) whose feasible count stays at or above `x_fraction` (0.7) of the best.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from flexflip_cli.errors import InputError

REQUIRED = ("x_mm", "z_mm", "theta_deg", "success")
_TRUE = {"1", "1.0", "true", "t", "yes", "y", "success"}
_FALSE = {"0", "0.0", "false", "f", "no", "n", "failure"}


def load_trials(path: str | Path) -> pd.DataFrame:
    """Trials from a run directory or a CSV with the pinned columns; bad input is InputError."""
    from flexflip_cli.store import read_trials

    path = Path(path)
    if path.is_dir():
        return read_trials(path)
    if not path.exists():
        raise InputError(f"no such run directory or CSV: {path}")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as exc:
        raise InputError(f"{path}: not a readable CSV ({exc.__class__.__name__})") from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"{path}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    return df


def judged(df: pd.DataFrame) -> pd.DataFrame:
    """Only the trials that say something about the configuration: success or failure."""
    missing = [c for c in ("x_mm", "z_mm", "theta_deg") if c not in df.columns]
    if missing or ("success" not in df.columns and "outcome" not in df.columns):
        raise InputError(f"trial table lacks {', '.join(missing) or 'success'}")
    out = df
    if "outcome" in df.columns:
        outcome = df["outcome"].astype(str).str.strip().str.lower()
        out = df[outcome.isin(["success", "failure"])].copy()
        if "success" not in out.columns or out["success"].isna().all():
            out["success"] = (outcome[out.index] == "success").astype(int)
    success = out["success"].map(_as_bool)
    bad = success.isna() & out["success"].notna()
    if bad.any():
        raise InputError(f"success column has values that are not 0/1 or true/false: {out['success'][bad].iloc[0]!r}")
    out = out.assign(success=success).dropna(subset=["success", "x_mm", "z_mm", "theta_deg"])
    try:
        out = out.astype({"x_mm": float, "z_mm": float, "theta_deg": float, "success": int})
    except (TypeError, ValueError) as exc:
        raise InputError(f"non-numeric configuration values: {exc}") from None
    return out


def _as_bool(v: Any) -> float:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return np.nan
    s = str(v).strip().lower()
    if s in _TRUE:
        return 1.0
    if s in _FALSE:
        return 0.0
    return np.nan


def config_rates(df: pd.DataFrame) -> pd.DataFrame:
    """One row per configuration: x_mm, z_mm, theta_deg, n, k, rate."""
    g = df.groupby(["x_mm", "z_mm", "theta_deg"], sort=True)["success"]
    out = g.agg(n="count", k="sum").reset_index()
    out["rate"] = out["k"] / out["n"]
    return out


@dataclass(frozen=True)
class Law:
    """θ̂ = slope · z + intercept (deg, mm), fitted over the feasible configurations."""

    slope_deg_per_mm: float
    intercept_deg: float
    r2: float
    residual_std_deg: float
    n: int

    def theta(self, z_mm: float) -> float:
        return self.slope_deg_per_mm * z_mm + self.intercept_deg


@dataclass(frozen=True)
class FitResult:
    """The paper's analysis of one set of trials."""

    n_trials: int
    n_configs: int
    n_feasible: int
    threshold: float
    law: Law
    x_interval_mm: tuple[float, float] | None
    feasible_per_x: dict[float, int]
    x_fraction: float
    z_range_mm: tuple[float, float]
    method: str = "threshold"
    extra: dict[str, Any] = field(default_factory=dict)

    def recommended(self, z_step_mm: float = 1.0) -> list[dict[str, float]]:
        """x in the interval, θ = θ̂(z) for z in the tested range."""
        if self.x_interval_mm is None:
            return []
        xs = [x for x in sorted(self.feasible_per_x) if self.x_interval_mm[0] <= x <= self.x_interval_mm[1]]
        zs = np.arange(self.z_range_mm[0], self.z_range_mm[1] + 1e-9, z_step_mm)
        return [{"x_mm": x, "z_mm": float(z), "theta_deg": round(self.law.theta(float(z)), 2)} for x in xs for z in zs]

    def to_json(self) -> dict[str, Any]:
        law = {
            "slope_deg_per_mm": self.law.slope_deg_per_mm,
            "intercept_deg": self.law.intercept_deg,
            "r2": self.law.r2,
            "residual_std_deg": self.law.residual_std_deg,
            "n": self.law.n,
        }
        law.update(self.extra.get("law", {}))
        out = {
            "method": self.method,
            "n_trials": self.n_trials,
            "n_configs": self.n_configs,
            "n_feasible": self.n_feasible,
            "threshold": self.threshold,
            "law": law,
            "x_interval_mm": list(self.x_interval_mm) if self.x_interval_mm else None,
            "x_fraction": self.x_fraction,
            "feasible_per_x": {_fmt_x(x): n for x, n in sorted(self.feasible_per_x.items())},
        }
        out.update({k: v for k, v in self.extra.items() if k != "law"})
        return out


def _fmt_x(x: float) -> str:
    return f"{x:g}"


def x_interval(feasible_per_x: dict[float, int], fraction: float) -> tuple[float, float] | None:
    """The contiguous run of grid x around the best x whose count stays ≥ fraction × best.

    Ties for the best x are broken toward the middle of the tied values.
    """
    if not feasible_per_x:
        return None
    xs = sorted(feasible_per_x)
    counts = [feasible_per_x[x] for x in xs]
    best = max(counts)
    if best == 0:
        return None
    tied = [i for i, c in enumerate(counts) if c == best]
    i_best = tied[len(tied) // 2]
    floor = fraction * best
    lo = hi = i_best
    while lo > 0 and counts[lo - 1] >= floor:
        lo -= 1
    while hi < len(xs) - 1 and counts[hi + 1] >= floor:
        hi += 1
    return (xs[lo], xs[hi])


def ols_law(z: np.ndarray, theta: np.ndarray) -> Law:
    if len(z) < 2 or np.ptp(z) == 0:
        raise InputError(f"too few feasible configurations to fit a law ({len(z)} with distinct z needed ≥ 2)")
    r = stats.linregress(z, theta)
    resid = theta - (r.slope * z + r.intercept)
    dof = max(1, len(z) - 2)
    return Law(float(r.slope), float(r.intercept), float(r.rvalue**2), float(np.sqrt(resid @ resid / dof)), len(z))


def fit_law(df: pd.DataFrame, threshold: float = 0.6, x_fraction: float = 0.7) -> FitResult:
    """The paper's threshold method on a trial table."""
    if not 0 < threshold <= 1:
        raise InputError(f"--threshold must be in (0, 1], got {threshold:g}")
    if not 0 < x_fraction <= 1:
        raise InputError(f"--x-fraction must be in (0, 1], got {x_fraction:g}")
    trials = judged(df)
    if trials.empty:
        raise InputError("no trials with outcome success or failure to fit")
    rates = config_rates(trials)
    feasible = rates[rates["rate"] >= threshold - 1e-12]
    law = ols_law(feasible["z_mm"].to_numpy(), feasible["theta_deg"].to_numpy())
    per_x = {float(x): 0 for x in rates["x_mm"].unique()}
    per_x.update({float(x): int(n) for x, n in feasible.groupby("x_mm").size().items()})
    return FitResult(
        n_trials=len(trials),
        n_configs=len(rates),
        n_feasible=len(feasible),
        threshold=threshold,
        law=law,
        x_interval_mm=x_interval(per_x, x_fraction),
        feasible_per_x=per_x,
        x_fraction=x_fraction,
        z_range_mm=(float(rates["z_mm"].min()), float(rates["z_mm"].max())),
    )


def format_fit(fit: FitResult) -> str:
    """A readable summary: the law, the x interval and the feasible count per x."""
    law = fit.law
    lines = [
        f"trials {fit.n_trials}   configurations {fit.n_configs}   feasible {fit.n_feasible} (rate ≥ {fit.threshold:g})",
        f"law      θ̂ = {law.slope_deg_per_mm:+.3f} z {law.intercept_deg:+.2f}   (deg, mm; R² {law.r2:.3f}, "
        f"residual sd {law.residual_std_deg:.2f}°, n {law.n})",
    ]
    ci = fit.extra.get("law", {})
    if "slope_ci95" in ci:
        lines.append(
            f"         slope 95% [{ci['slope_ci95'][0]:+.3f}, {ci['slope_ci95'][1]:+.3f}]   "
            f"intercept 95% [{ci['intercept_ci95'][0]:.2f}, {ci['intercept_ci95'][1]:.2f}]"
        )
    if fit.x_interval_mm:
        lines.append(f"x        {fit.x_interval_mm[0]:g} ≤ x ≤ {fit.x_interval_mm[1]:g} mm "
                     f"(feasible count ≥ {fit.x_fraction:g} × best)")  # fmt: skip
    else:
        lines.append("x        no interval (no feasible configuration)")
    lines.append("")
    lines.append("   x (mm)  feasible (z, θ)")
    best = max(fit.feasible_per_x.values()) or 1
    for x, n in sorted(fit.feasible_per_x.items()):
        inside = fit.x_interval_mm is not None and fit.x_interval_mm[0] <= x <= fit.x_interval_mm[1]
        lines.append(f"   {x:6g}  {n:4d}  {'█' * round(30 * n / best):<30} {'◀' if inside else ''}")
    return "\n".join(lines)
