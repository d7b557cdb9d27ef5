"""Planted-truth trial tables for the analysis tests (no rig, no simulator)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import special

PHASES = ("move", "localize", "fix", "flex", "judge", "reset")


@dataclass(frozen=True)
class PlantedBand:
    """Truth of a synthetic sweep: P = peak(x)·exp(−½((θ − a z − b)/w(x))²); mm and deg."""

    slope_deg_per_mm: float = -0.9
    intercept_deg: float = 120.5
    peak_logit: tuple[float, float, float] = (2.5, 0.0, -3.0)   # in u = (x − 60)/30
    log_width: tuple[float, float, float] = (float(np.log(1.6)), 0.0, -0.4)
    x_mm: tuple[float, ...] = (30, 40, 50, 60, 70, 80, 90)
    z_mm: tuple[float, ...] = tuple(float(z) for z in range(116, 136))
    theta_deg: tuple[float, ...] = tuple(float(t) for t in range(0, 13))
    repeats: int = 5

    def probability(self, x_mm: np.ndarray, z_mm: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
        """Planted success probability (0–1)."""
        u = (np.asarray(x_mm, float) - 60.0) / 30.0
        peak = special.expit(np.polynomial.polynomial.polyval(u, self.peak_logit))
        width = np.exp(np.polynomial.polynomial.polyval(u, self.log_width))
        r = np.asarray(theta_deg, float) - self.slope_deg_per_mm * np.asarray(z_mm, float) \
            - self.intercept_deg
        return peak * np.exp(-0.5 * (r / width) ** 2)


def make_band_trials(seed: int, truth: PlantedBand = PlantedBand(), *,
                     fault_fraction: float = 0.0) -> pd.DataFrame:
    """A full trials table (DESIGN.md columns) drawn from the planted band, in grid order.

    With the paper's law on θ 0–12°, the band's centre leaves the θ range for z < 121 mm, so the
    range is not symmetric about the band there.
    """
    rng = np.random.default_rng(seed)
    x, z, t = np.meshgrid(truth.x_mm, truth.z_mm, truth.theta_deg, indexing="ij")
    x, z, t = x.ravel(), z.ravel(), t.ravel()
    n_cfg = x.size
    config_index = np.repeat(np.arange(n_cfg), truth.repeats)
    repeat = np.tile(np.arange(truth.repeats), n_cfg)
    xs, zs, ts = x[config_index], z[config_index], t[config_index]
    success = (rng.random(xs.size) < truth.probability(xs, zs, ts)).astype(float)
    outcome = np.where(success == 1.0, "success", "failure").astype(object)
    fault = rng.random(xs.size) < fault_fraction
    outcome[fault] = "fault"
    success[fault] = np.nan
    failure_mode = np.where(outcome == "failure",
                            np.where(ts > truth.slope_deg_per_mm * zs + truth.intercept_deg,
                                     "tip_not_pocketed", "stuck_on_table"), "")
    start = pd.Timestamp("2024-05-01T08:00:00Z")
    duration = 20.0 + rng.random(xs.size)
    started = start + pd.to_timedelta(np.cumsum(duration) - duration, unit="s")
    phases = [json.dumps({p: round(float(v), 3) for p, v in zip(PHASES, row)})
              for row in rng.uniform([6, 1, 1, 2, 2, 6], [7, 2, 1.5, 2.5, 3, 7], (xs.size, 6))]
    return pd.DataFrame({
        "trial_index": np.arange(xs.size), "config_index": config_index, "repeat": repeat,
        "x_mm": xs, "z_mm": zs, "theta_deg": ts, "outcome": outcome,
        "failure_mode": failure_mode, "success": success,
        "started_at": started.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "duration_s": duration,
        "phase_s": phases,
    })
