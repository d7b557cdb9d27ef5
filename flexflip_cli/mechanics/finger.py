"""Constant-curvature soft fingers: tip pose against pressure, the table clip, curvature fits.

Frames. The hand frame H has its origin at the hand reference point (TCP, between the finger
bases), x_h along the strip's X and z_h along Z when θ = 0 (palm down). A point p_H maps to the
strip frame S as (x, z) + R(θ) p_H with R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]], so positive θ
raises finger #2, which sits on the tip side (−x_h). Each finger is an arc of length ℓ leaving
its base at `finger_angle_deg / 2` from the palm normal and curling towards the palm with
curvature k_per_mpa × p (the paper's Fig. 5; its source numbers it so).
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
    # R² of the through-origin model against the mean (the usual definition for the curvature figure's line).
    ss_res = float(np.sum((k - slope * p) ** 2))
    ss_tot = float(np.sum((k - k.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else float(stats.pearsonr(p, k)[0] ** 2)
    return CurvatureFit(slope, r2, int(p.size))


def curvature_from_image(image: np.ndarray, mm_per_px: float) -> float:
    """Curvature (1/mm) of the centreline of the dark finger arc in an image (scale mm_per_px).

    Otsu segmentation and the largest dark region; its distance transform peaks on the centreline
    (the medial axis of a band of constant thickness), so the pixels deeper than 0.7 of the
    half-thickness form a thin band centred on it. A geometric circle fit (least squares of the
    radial residuals, from an algebraic Kåsa start) to that band gives the centreline radius. The
    ridge band's own width (0.3 of the thickness) biases the radius by only w² / (12 R). A flat or
    round end cap keeps its ridge on the centreline or cuts it short (the 45° branches of a
    square end fall below the depth cut). Fitting the outline instead mixes the inner and outer
    edges and the end caps, which on a thick, gently bent finger overstates the curvature.
    """
    import cv2  # lazily: analysis code must import without OpenCV
    from scipy.optimize import least_squares

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    _, mask = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    count, labels, stats_cc, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count < 2:
        raise ValueError("no finger found in the image")
    biggest = 1 + int(np.argmax(stats_cc[1:, cv2.CC_STAT_AREA]))
    finger = np.where(labels == biggest, 255, 0).astype(np.uint8)
    # Pad so that a finger touching the border still has a boundary there.
    finger = cv2.copyMakeBorder(finger, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=0)
    depth = cv2.distanceTransform(finger, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    half = float(np.percentile(depth[finger > 0], 99.5))
    rows, cols = np.nonzero(depth >= 0.7 * half)
    if rows.size < 10:
        raise ValueError("finger too thin to find its centreline")
    pts = np.column_stack([cols, rows]).astype(float)
    pts -= pts.mean(axis=0)
    a = np.column_stack([2 * pts[:, 0], 2 * pts[:, 1], np.ones(len(pts))])
    (cx, cy, c), *_ = np.linalg.lstsq(a, (pts**2).sum(axis=1), rcond=None)
    r0 = float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))
    extent = float(np.ptp(pts, axis=0).max())
    if not np.isfinite(r0) or r0 > 1e4 * max(extent, 1.0):
        return 0.0  # a straight finger (no pressure): the circle is a line

    def residual(v: np.ndarray) -> np.ndarray:
        return np.hypot(pts[:, 0] - v[0], pts[:, 1] - v[1]) - v[2]

    cx, cy, r = least_squares(residual, [cx, cy, r0], x_scale="jac").x
    return 1.0 / (abs(float(r)) * mm_per_px)


def read_curvature_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Columns p_mpa, curvature_per_mm from a CSV file."""
    import pandas as pd

    df = pd.read_csv(path)
    missing = {"p_mpa", "curvature_per_mm"} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    return df["p_mpa"].to_numpy(float), df["curvature_per_mm"].to_numpy(float)


def plot_curvature_fit(pressures_mpa: np.ndarray, curvatures_per_mm: np.ndarray, fit: CurvatureFit,
                       path: Path, width: str = "single") -> tuple[Path, Path]:
    """The curvature figure (the paper's Fig. 5) as PNG and SVG (see `curvature_figure`)."""
    from flexflip_cli.mechanics.figstyle import save

    return save(curvature_figure(pressures_mpa, curvatures_per_mm, fit, width), path)


def curvature_figure(pressures_mpa: np.ndarray, curvatures_per_mm: np.ndarray, fit: CurvatureFit,
                     width: str = "single"):
    """Curvature against pressure with the fitted line through the origin and its R²."""
    from flexflip_cli.mechanics.figstyle import new_figure

    fig = new_figure(width, 0.75)
    ax = fig.add_subplot()
    p = np.asarray(pressures_mpa, dtype=float)
    ax.plot(p, curvatures_per_mm, "o", ms=3.5, color="tab:blue", label="measured")
    line = np.linspace(0.0, float(p.max()) * 1.05, 50)
    ax.plot(line, fit.k_per_mpa * line, color="tab:red",
            label=f"κ = {fit.k_per_mpa:.4g} p   (R² = {fit.r2:.4f}, n = {fit.n})")
    ax.set_xlabel("Pressure p (MPa)")
    ax.set_ylabel("Curvature κ (1/mm)")
    ax.set_xlim(0.0, line[-1])
    ax.set_ylim(bottom=0.0)
    ax.legend(loc="upper left", frameon=False)
    return fig

