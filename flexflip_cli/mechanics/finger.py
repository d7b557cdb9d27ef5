"""Constant-curvature soft fingers: tip pose against pressure, the table clip, curvature fits.

Frames. The hand frame H has its origin at the hand reference point (TCP, between the finger
bases), x_h along the strip's X and z_h along Z when θ = 0 (palm down). A point p_H maps to the
strip frame S as (x, z) + R(θ) p_H with R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]], so positive θ
raises finger #2, which sits on the tip side (−x_h). Each finger is an arc of length ℓ leaving
its base at `finger_angle_deg / 2` from the palm normal and curling towards the palm with
curvature k_per_mpa × p (the paper's Fig. 4).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class FingerGeometry:
    """Hand geometry in mm / degrees; curvature per pressure in 1/(mm·MPa)."""

    length_mm: float
    base_offset_mm: float  # each base sits this far from the TCP along x_h
    base_depth_mm: float  # and this far below it (along −z_h)
    finger_angle_deg: float  # angle between the two fingers at the base (paper: 90°)
    k_per_mpa: float

    def curvature_per_mm(self, p_mpa: np.ndarray | float) -> np.ndarray:
        """Curvature (1/mm) of a finger at pressure p (MPa)."""
        return self.k_per_mpa * np.asarray(p_mpa, dtype=float)

    def tip_in_hand(self, finger: int, p_mpa: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip (x_h, z_h) in mm and tangent angle (rad from +x_h) of finger 1 or 2 at pressure p."""
        if finger not in (1, 2):
            raise ValueError("finger is 1 or 2")
        side = -1.0 if finger == 2 else 1.0
        half = np.radians(self.finger_angle_deg / 2.0)
        # Finger #2 points down and towards −x_h; curling towards the palm turns it counter-clockwise.
        a0 = -np.pi / 2 + side * half
        kappa = -side * self.curvature_per_mm(p_mpa)
        ell = self.length_mm
        turn = kappa * ell
        small = np.abs(turn) < 1e-9
        safe = np.where(small, 1.0, kappa)
        dx = np.where(small, ell * np.cos(a0), (np.sin(a0 + turn) - np.sin(a0)) / safe)
        dz = np.where(small, ell * np.sin(a0), -(np.cos(a0 + turn) - np.cos(a0)) / safe)
        return side * self.base_offset_mm + dx, -self.base_depth_mm + dz, a0 + turn


def hand_to_strip(x_mm: float, z_mm: float, theta_deg: float, xh: np.ndarray, zh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (mm) from the hand frame to the strip frame S for the configuration (x, z, θ)."""
    t = np.radians(theta_deg)
    c, s = np.cos(t), np.sin(t)
    return x_mm + c * xh + s * zh, z_mm - s * xh + c * zh


@dataclass(frozen=True)
class TipPath:
    """Finger #2's tip in S (mm) over a pressure ramp: nominal, and clipped by the table."""

    p_mpa: np.ndarray
    x_mm: np.ndarray
    z_nominal_mm: np.ndarray
    z_mm: np.ndarray  # max(z_nominal, 0): the table stops the tip, the compliant finger yields

    @property
    def penetration_mm(self) -> float:
        """How far the nominal path goes below the table (0 if it never does)."""
        return float(max(0.0, -np.min(self.z_nominal_mm)))


def tip_path(geom: FingerGeometry, x_mm: float, z_mm: float, theta_deg: float, p_max_mpa: float, n: int = 200) -> TipPath:
    """Finger #2's tip path in S as its pressure rises from 0 to p_max (MPa)."""
    p = np.linspace(0.0, p_max_mpa, n)
    xh, zh, _ = geom.tip_in_hand(2, p)
    xs, zs = hand_to_strip(x_mm, z_mm, theta_deg, xh, zh)
    return TipPath(p, xs, zs, np.maximum(zs, 0.0))


@dataclass(frozen=True)
class CurvatureFit:
    """Curvature = k_per_mpa × p (through the origin) with its R²."""

    k_per_mpa: float
    r2: float
    n: int


def fit_curvature(pressures_mpa: np.ndarray, curvatures_per_mm: np.ndarray) -> CurvatureFit:
    """Least-squares slope through the origin of curvature (1/mm) on pressure (MPa), and R²."""
    p = np.asarray(pressures_mpa, dtype=float)
    k = np.asarray(curvatures_per_mm, dtype=float)
    if p.size < 2 or p.size != k.size or not (np.all(np.isfinite(p)) and np.all(np.isfinite(k))):
        raise ValueError("need at least two finite (pressure, curvature) pairs of equal count")
    slope = float(np.dot(p, k) / np.dot(p, p))
    # R² of the through-origin model against the mean (the usual definition for Fig. 4's line).
    ss_res = float(np.sum((k - slope * p) ** 2))
    ss_tot = float(np.sum((k - k.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else float(stats.pearsonr(p, k)[0] ** 2)
    return CurvatureFit(slope, r2, int(p.size))


def curvature_from_image(image: np.ndarray, mm_per_px: float) -> float:
    """Curvature (1/mm) of the dark finger arc in an image (scale mm_per_px).

    Otsu segmentation, an algebraic (Kåsa) circle fit to the outline for the centre, and the
    centre-line radius as the mean of the inner and outer edge radii around it.
    """
    import cv2  # lazily: analysis code must import without OpenCV

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    _, mask = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise ValueError("no finger found in the image")
    pts = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(float)
    # Kåsa fits: the whole outline splits into the inner and outer edge around its circle; each
    # edge is then fitted on its own and the centre line lies at the mean of the two radii.
    def kasa(q: np.ndarray) -> tuple[float, float, float]:
        a = np.column_stack([2 * q[:, 0], 2 * q[:, 1], np.ones(len(q))])
        cx, cy, c = np.linalg.lstsq(a, (q**2).sum(axis=1), rcond=None)[0]
        return float(cx), float(cy), float(np.sqrt(c + cx * cx + cy * cy))

    cx, cy, r0 = kasa(pts)
    r = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
    inner, outer = kasa(pts[r < r0])[2], kasa(pts[r >= r0])[2]
    return 1.0 / (0.5 * (inner + outer) * mm_per_px)


def read_curvature_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Columns p_mpa, curvature_per_mm from a CSV file."""
    import pandas as pd

    df = pd.read_csv(path)
    missing = {"p_mpa", "curvature_per_mm"} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    return df["p_mpa"].to_numpy(float), df["curvature_per_mm"].to_numpy(float)
