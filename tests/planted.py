"""Planted truths for the coverage study, drawn trial by trial by a mechanism of their own.

Written apart from the fitter (analysis/band.py): a trial succeeds by chance with probability
`floor`; otherwise it lapses (fails whatever the configuration) with probability `lapse`;
otherwise it succeeds when a uniform draw falls under the core band at its configuration. The
core band is Gaussian in the θ offset from the planted line, or flat-topped with logistic edges
(a shape the band model does not have: the model-mismatch family).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

PAPER_X = (30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
PAPER_Z = tuple(float(z) for z in range(116, 136))
PAPER_THETA = tuple(float(t) for t in range(0, 13))


@dataclass(frozen=True)
class Truth:
    """One planted sweep: line θ = slope·z + intercept, per-x core peak and width, floor, lapse."""

    slope: float
    intercept: float
    peak_by_x: tuple[float, ...]
    width_by_x: tuple[float, ...]
    floor: float = 0.0
    lapse: float = 0.0
    flat_top: bool = False
    width_ratio_above: float = 1.0   # lopsided: the band this many times wider above its line
    curvature: float = 0.0           # curved: θ centre += curvature·(z − 125.5)² (deg/mm²)
    peak_drop_per_mm: float = 0.0    # the peak falls by this share per mm of z above 125.5
    repeats: int = 5
    x_mm: tuple[float, ...] = PAPER_X
    z_mm: tuple[float, ...] = PAPER_Z
    theta_deg: tuple[float, ...] = PAPER_THETA

    def core(self, x: np.ndarray, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Chance of an on-band success before floor and lapse."""
        j = np.searchsorted(np.asarray(self.x_mm), x)
        dz = z - 125.5
        peak = np.clip(np.asarray(self.peak_by_x)[j] * (1.0 - self.peak_drop_per_mm * dz), 0, 1)
        width = np.asarray(self.width_by_x)[j]
        signed = t - (self.slope * z + self.intercept + self.curvature * dz * dz)
        width = np.where(signed > 0, width * self.width_ratio_above, width)
        offset = np.abs(signed)
        if self.flat_top:
            # Flat top out to 1.3 widths, logistic edges 0.25 width wide.
            return peak / (1.0 + np.exp(np.clip((offset - 1.3 * width) / (0.25 * width), -50, 50)))
        return peak * np.exp(-0.5 * (offset / width) ** 2)

    def rate(self, x: np.ndarray, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        """True success probability: chance, or no lapse and an on-band success."""
        return self.floor + (1.0 - self.floor) * (1.0 - self.lapse) * self.core(x, z, t)

    def cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, z, t = np.meshgrid(self.x_mm, self.z_mm, self.theta_deg, indexing="ij")
        return x.ravel(), z.ravel(), t.ravel()

    def trials(self, rng: np.random.Generator) -> pd.DataFrame:
        """Every trial of the sweep, drawn event by event."""
        x, z, t = (np.repeat(a, self.repeats) for a in self.cells())
        chance = rng.random(x.size) < self.floor
        lapsed = rng.random(x.size) < self.lapse
        on_band = rng.random(x.size) < self.core(x, z, t)
        success = chance | (~lapsed & on_band)
        return pd.DataFrame({"x_mm": x, "z_mm": z, "theta_deg": t,
                             "success": success.astype(float),
                             "outcome": np.where(success, "success", "failure")})

    def centre_line(self) -> tuple[float, float]:
        """(slope, intercept) of the least-squares line through the planted centre line over the
        tested z (the line itself unless it is curved)."""
        z = np.asarray(self.z_mm, float)
        slope, intercept = np.polyfit(z, self.slope * z + self.intercept + self.curvature * (z - 125.5) ** 2, 1)
        return float(slope), float(intercept)

    def centre_mid(self, z_mid: float = 125.5) -> float:
        """θ of the band's centre at z_mid (deg): the midpoint of its two half-peak edges at the x
        of the highest peak, on the least-squares line through the centre over the tested z."""
        slope, intercept = self.centre_line()
        line = slope * z_mid + intercept
        width = float(np.asarray(self.width_by_x)[int(np.argmax(self.peak_by_x))])
        if self.flat_top:  # half-peak of the logistic edge: 1.3 widths out
            half = 1.3 * width
        else:
            half = width * math.sqrt(2.0 * math.log(2.0))
        return line + 0.5 * (self.width_ratio_above - 1.0) * half

    def rule_line(self, threshold: float = 0.6) -> tuple[float, float]:
        """The threshold rule's line when every configuration's true rate is known."""
        x, z, t = self.cells()
        feasible = self.rate(x, z, t) >= threshold
        if feasible.sum() < 2 or np.ptp(z[feasible]) == 0:
            return math.nan, math.nan
        slope, intercept = np.polyfit(z[feasible], t[feasible], 1)
        return float(slope), float(intercept)

    def rule_x_interval(self, threshold: float = 0.6, fraction: float = 0.7) -> tuple[float, float]:
        """The rule's x interval on the true rates: the run around the best x ≥ fraction·best."""
        x, z, t = self.cells()
        feasible = self.rate(x, z, t) >= threshold
        counts = np.array([feasible[x == xv].sum() for xv in self.x_mm], dtype=float)
        best = int(np.argmax(counts))
        lo = best
        while lo > 0 and counts[lo - 1] >= fraction * counts[best]:
            lo -= 1
        hi = best
        while hi < len(counts) - 1 and counts[hi + 1] >= fraction * counts[best]:
            hi += 1
        return self.x_mm[lo], self.x_mm[hi]


FAMILIES: tuple[str, ...] = ("clipped", "floor_lapse", "x_varying", "three_repeats",
                             "other_law", "flat_top")
MODEL_HOLDS = {f: f != "flat_top" for f in FAMILIES}
# Bands the plain band model does not describe, for its asymmetric and curved variants.
VARIANT_FAMILIES: tuple[str, ...] = ("lopsided", "curved")


def _x_profile(rng: np.random.Generator, best_x: float, spread: float, peak_max: float,
               width_mid: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    d = (np.asarray(PAPER_X) - best_x) / 30.0
    peak = peak_max * np.exp(-spread * d ** 2)
    width = width_mid * np.exp(-0.5 * spread * d ** 2)
    return tuple(np.clip(peak, 0.02, 1.0)), tuple(np.maximum(width, 0.6))


def draw_truth(family: str, rng: np.random.Generator) -> Truth:
    """A random planted truth of one family (the paper's grid unless the family says)."""
    slope = rng.uniform(-1.0, -0.8)
    theta_127 = rng.uniform(5.0, 7.5)
    intercept = theta_127 - slope * 127.0
    peak, width = _x_profile(rng, 60.0, rng.uniform(1.5, 4.0), rng.uniform(0.85, 1.0),
                             rng.uniform(1.2, 2.2))
    kw: dict = {}
    if family == "clipped":
        pass
    elif family == "floor_lapse":
        kw = {"floor": rng.uniform(0.0, 0.10), "lapse": rng.uniform(0.0, 0.05)}
    elif family == "x_varying":
        peak, width = _x_profile(rng, rng.choice([50.0, 60.0, 70.0]), rng.uniform(5.0, 9.0),
                                 rng.uniform(0.8, 0.95), rng.uniform(1.5, 2.8))
        kw = {"floor": rng.uniform(0.0, 0.05), "lapse": rng.uniform(0.0, 0.05)}
    elif family == "three_repeats":
        kw = {"floor": rng.uniform(0.0, 0.10), "lapse": rng.uniform(0.0, 0.05), "repeats": 3}
    elif family == "other_law":
        slope = rng.uniform(-1.4, -0.5)
        z_mid = 125.5
        intercept = rng.uniform(3.0, 9.0) - slope * z_mid
        peak, width = _x_profile(rng, rng.choice([40.0, 50.0, 70.0, 80.0]), rng.uniform(2.0, 5.0),
                                 rng.uniform(0.8, 1.0), rng.uniform(1.0, 2.5))
        kw = {"floor": rng.uniform(0.0, 0.08), "lapse": rng.uniform(0.0, 0.05)}
    elif family == "flat_top":
        kw = {"floor": rng.uniform(0.0, 0.05), "lapse": rng.uniform(0.0, 0.03), "flat_top": True}
    elif family == "lopsided":  # one edge sharp, one soft: 1.6–2.5 times wider on one side
        ratio = math.exp(rng.choice([-1.0, 1.0]) * rng.uniform(0.45, 0.9))
        kw = {"floor": rng.uniform(0.0, 0.05), "lapse": rng.uniform(0.0, 0.03), "width_ratio_above": ratio}
    elif family == "curved":  # the centre line bends by 1–3° at the ends of the z range
        kw = {"floor": rng.uniform(0.0, 0.05), "lapse": rng.uniform(0.0, 0.03),
              "curvature": rng.choice([-1.0, 1.0]) * rng.uniform(0.011, 0.033)}
    else:
        raise ValueError(family)
    return Truth(slope, intercept, peak, width, **kw)
