"""The fitted z–θ law and x interval, shared by the threshold and band methods."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from flexflip_cli.analysis.load import counted_mask
from flexflip_cli.analysis.threads import in_halves
from flexflip_cli.errors import InputError

NAN_PAIR: tuple[float, float] = (math.nan, math.nan)


@dataclass(frozen=True)
class ConfigCounts:
    """Per-configuration trial counts: arrays aligned by configuration (mm, deg, counts)."""

    x_mm: np.ndarray
    z_mm: np.ndarray
    theta_deg: np.ndarray
    n: np.ndarray
    k: np.ndarray

    @property
    def n_trials(self) -> int:
        return int(self.n.sum())

    @property
    def rate(self) -> np.ndarray:
        """Observed success rate per configuration (0–1)."""
        return self.k / self.n

    @property
    def grid_x_mm(self) -> np.ndarray:
        """Sorted distinct x values tested (mm)."""
        return np.unique(self.x_mm)


def count_configs(df: pd.DataFrame) -> ConfigCounts:
    """Successes and counted trials per distinct (x, z, θ); raises InputError if none counted."""
    keep = counted_mask(df)
    if not keep.any():
        raise InputError("no success/failure trials to fit")
    every = bool(keep.all())
    coords = [_floats(df[c]) if every else _floats(df[c])[keep] for c in ("x_mm", "z_mm", "theta_deg")]
    ranges = [(float(c.min()), float(c.max())) for c in coords]  # counted: no NaN left
    if not all(math.isfinite(lo) and math.isfinite(hi) for lo, hi in ranges):
        bad = int(np.logical_or.reduce([~np.isfinite(c) for c in coords]).sum())
        raise InputError(f"{bad} counted trial(s) have an infinite x_mm, z_mm or theta_deg")
    success = _floats(df["success"]) if every else _floats(df["success"])[keep]
    # Each coordinate coded (see _codes) and the three codes made one key: a million trials
    # on a grid hold a few thousand keys, so counting them is a bincount rather than a
    # three-column groupby of the whole frame.
    counted = _count_on_whole_grid(coords, success, ranges)
    if counted is not None:
        values, n_all, k_all = counted
        used = np.flatnonzero(n_all)
        n, k = n_all[used], k_all[used]
    else:
        codes, values = zip(*(_codes(c, *r) for c, r in zip(coords, ranges)))
        key = _key(codes, [v.size for v in values])
        used, index = np.unique(key, return_inverse=True)
        n, k = np.bincount(index), np.bincount(index, weights=success, minlength=used.size)
    sizes = [v.size for v in values]
    x_code, rest = np.divmod(used, sizes[1] * sizes[2])
    z_code, t_code = np.divmod(rest, sizes[2])
    x, z, t = (np.asarray(v, float)[c] for v, c in zip(values, (x_code, z_code, t_code)))
    order = np.lexsort((t, z, x))  # configurations sorted by x, then z, then θ
    return ConfigCounts(x_mm=x[order], z_mm=z[order], theta_deg=t[order],
                        n=n[order].astype(np.int64), k=k[order].round().astype(np.int64))


_WHOLE_SPAN = 1 << 16  # whole-number coordinates spanning at most this many values: codes by subtraction


def _short_span(lo: float, hi: float) -> bool:
    """Whole numbers between lo and hi can be coded by subtracting lo (few values, exact)."""
    return hi - lo < _WHOLE_SPAN and -2.0 ** 52 < lo and hi < 2.0 ** 52


def _key(codes, sizes) -> np.ndarray:
    """One int64 key per trial from its three coordinate codes (x-major)."""
    key = np.multiply(codes[0], sizes[1], dtype=np.int64)
    key += codes[1]
    key *= sizes[2]
    key += codes[2]
    return key


def _count_on_whole_grid(coords: list[np.ndarray], success: np.ndarray,
                         ranges: list[tuple[float, float]]):
    """(values per axis, trials and successes per cell of their product grid) when every
    coordinate is a whole number over a short span and that grid is not far larger than the
    trials; None otherwise (codes by hashing, `_codes`).

    Counted in two halves on two threads (`in_halves`); the halves' counts add up exactly
    (whole numbers), so the result is a single pass's.
    """
    if not all(_short_span(lo, hi) for lo, hi in ranges):
        return None
    values = [np.arange(int(lo), int(hi) + 1, dtype=float) for lo, hi in ranges]
    sizes = [v.size for v in values]
    cells = math.prod(sizes)
    if cells > max(4 * success.size, 1 << 16):  # scattered values: the grid would dwarf the trials
        return None

    def half(rows: slice):
        codes = []
        for c, (lo, _) in zip(coords, ranges):
            whole = c[rows].astype(np.int64)
            if not np.array_equal(whole, c[rows]):
                return None
            whole -= int(lo)
            codes.append(whole)
        key = _key(codes, sizes)
        return (np.bincount(key, minlength=cells),
                np.bincount(key, weights=success[rows], minlength=cells))

    halves = in_halves(half, success.size)
    if any(h is None for h in halves):
        return None
    return values, sum(h[0] for h in halves), sum(h[1] for h in halves)


def _codes(values: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """(code per element, the values the codes stand for): values[codes] == the input, whose
    least and greatest values are lo and hi. Whole numbers over a short span (a grid in mm or
    degrees) are coded by subtracting the least of them, some codes then unused; anything else
    by pd.factorize (hashing, as a groupby does)."""
    if values.size:
        if _short_span(lo, hi):
            whole = values.astype(np.int64)
            if np.array_equal(whole, values):
                whole -= int(lo)
                return whole, np.arange(int(lo), int(hi) + 1, dtype=float)
    return pd.factorize(values)


def _floats(column: pd.Series) -> np.ndarray:
    """A column as float64 (NaN for missing), without a copy when it already is one."""
    if column.dtype == np.float64:
        return column.to_numpy()
    return column.to_numpy(float, na_value=np.nan)


def onehot_x(configs: ConfigCounts) -> np.ndarray:
    """(n_configs, n_x) indicator of each configuration's grid x: feasibility @ it = count per x."""
    x_index = np.searchsorted(configs.grid_x_mm, configs.x_mm)
    out = np.zeros((configs.x_mm.size, configs.grid_x_mm.size))
    out[np.arange(configs.x_mm.size), x_index] = 1.0
    return out


def check_fittable(configs: ConfigCounts) -> None:
    """Refuse counts no band model can be fitted to (InputError): no edge, one z or one θ."""
    n, k = int(configs.n.sum()), int(configs.k.sum())
    if k == 0:
        raise InputError(f"all {n} counted trials are failures: there is no band to fit")
    if k == n:
        raise InputError(f"all {n} counted trials are successes: the band's edges are not in the data")
    if np.unique(configs.z_mm).size < 2:
        raise InputError("the trials test a single z: a z–θ law needs at least two z values")
    if np.unique(configs.theta_deg).size < 2:
        raise InputError("the trials test a single θ: the band model needs at least two θ values")


@dataclass(frozen=True)
class LawFit:
    """θ̂ = slope·z + intercept (deg, mm) and the x interval (mm), with 95 % intervals."""

    method: str
    n_trials: int
    n_configs: int
    n_feasible: int
    threshold: float
    x_fraction: float
    slope_deg_per_mm: float
    intercept_deg: float
    r2: float
    slope_ci95: tuple[float, float]
    intercept_ci95: tuple[float, float]
    x_interval_mm: tuple[float, float]
    x_interval_ci95_mm: tuple[tuple[float, float], tuple[float, float]]
    feasible_per_x: tuple[tuple[float, int], ...]
    z_range_mm: tuple[float, float]
    theta_range_deg: tuple[float, float]
    residual_sd_deg: float
    z_mid_mm: float = math.nan
    theta_mid_ci95: tuple[float, float] = NAN_PAIR
    ci_method: str = ""
    ci_note: str | None = None
    x_end_frequency: tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...]] = ((), ())

    @property
    def theta_mid_deg(self) -> float:
        """θ̂ at the middle of the tested z range (deg): the law's best-determined value."""
        return float(self.theta_hat_deg(self.z_mid_mm))

    def theta_hat_deg(self, z_mm: np.ndarray | float) -> np.ndarray:
        """The law's wrist angle (deg) at height z (mm)."""
        return self.slope_deg_per_mm * np.asarray(z_mm, dtype=float) + self.intercept_deg

    def to_json(self) -> dict[str, object]:
        """The pinned `flexflip fit --json` layout; NaN becomes null."""
        return {
            "method": self.method,
            "n_trials": self.n_trials,
            "n_configs": self.n_configs,
            "n_feasible": self.n_feasible,
            "threshold": self.threshold,
            "x_fraction": self.x_fraction,
            "law": {
                "slope_deg_per_mm": _num(self.slope_deg_per_mm),
                "intercept_deg": _num(self.intercept_deg),
                "r2": _num(self.r2),
                "slope_ci95": [_num(v) for v in self.slope_ci95],
                "intercept_ci95": [_num(v) for v in self.intercept_ci95],
                "residual_sd_deg": _num(self.residual_sd_deg),
                "z_mid_mm": _num(self.z_mid_mm),
                "theta_mid_deg": _num(self.theta_mid_deg),
                "theta_mid_ci95": [_num(v) for v in self.theta_mid_ci95],
                "ci_method": self.ci_method,
                "ci_note": self.ci_note,
            },
            "x_interval_mm": [_num(v) for v in self.x_interval_mm],
            "x_interval_ci95_mm": [[_num(v) for v in pair] for pair in self.x_interval_ci95_mm],
            "x_interval_end_frequency": {
                side: {_x_key(x): round(f, 4) for x, f in freq}
                for side, freq in zip(("low", "high"), self.x_end_frequency)},
            "feasible_per_x": {_x_key(x): int(c) for x, c in self.feasible_per_x},
            "z_range_mm": [_num(v) for v in self.z_range_mm],
        }


def grid_fields(configs: ConfigCounts, threshold: float, x_fraction: float,
                feasible_per_x: np.ndarray) -> dict[str, object]:
    """The LawFit fields every method takes from the tested grid and the rule's settings."""
    return {
        "n_trials": int(configs.n.sum()),
        "n_configs": int(configs.n.size),
        "threshold": float(threshold),
        "x_fraction": float(x_fraction),
        "feasible_per_x": tuple((float(x), int(c))
                                for x, c in zip(configs.grid_x_mm, feasible_per_x)),
        "z_range_mm": (float(configs.z_mm.min()), float(configs.z_mm.max())),
        "theta_range_deg": (float(configs.theta_deg.min()), float(configs.theta_deg.max())),
        "z_mid_mm": mid_z_mm(configs),
    }


def mid_z_mm(configs: ConfigCounts) -> float:
    """The middle of the tested z range (mm), where θ̂ is reported with its interval."""
    return 0.5 * (float(configs.z_mm.min()) + float(configs.z_mm.max()))


def _num(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def _x_key(x_mm: float) -> str:
    return f"{x_mm:g}"


def r2_about_line(z_mm: np.ndarray, theta_deg: np.ndarray, slope: float,
                  intercept: float) -> tuple[float, float]:
    """R² and residual SD (deg) of points about a given line (not necessarily their OLS line)."""
    if z_mm.size < 2:
        return math.nan, math.nan
    resid = theta_deg - (slope * z_mm + intercept)
    ss_tot = float(np.sum((theta_deg - theta_deg.mean()) ** 2))
    ss_res = float(np.sum(resid ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else math.nan
    sd = math.sqrt(ss_res / (z_mm.size - 2)) if z_mm.size > 2 else math.nan
    return r2, sd


def recommended_configs(fit: LawFit, grid_z_mm: np.ndarray) -> pd.DataFrame:
    """Configurations to use: x in the interval, θ = θ̂(z) for each tested z (mm, deg)."""
    x_lo, x_hi = fit.x_interval_mm
    if not (math.isfinite(x_lo) and math.isfinite(fit.slope_deg_per_mm)):
        return pd.DataFrame(columns=["x_mm", "z_mm", "theta_deg", "theta_in_tested_range"])
    xs = [x for x, _ in fit.feasible_per_x if x_lo <= x <= x_hi]
    zs = np.unique(np.asarray(grid_z_mm, dtype=float))
    rows = []
    t_lo, t_hi = fit.theta_range_deg
    for x in xs:
        for z in zs:
            theta = float(fit.theta_hat_deg(z))
            rows.append({"x_mm": x, "z_mm": float(z), "theta_deg": round(theta, 2),
                         "theta_in_tested_range": bool(t_lo <= theta <= t_hi)})
    return pd.DataFrame(rows)
