"""201×101 energy map: time, points/s, and the ratio to a per-point scipy.optimize.minimize baseline."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.optimize import minimize

from flexflip_cli.mechanics.maps import compute_map


def _minimize_point(x: float, z: float, n: int = 40) -> float:
    """Discretised energy Σ (Δφ)² / (2 h) over n segment angles, clamped flat, ends at (x, z)."""
    h = 1.0 / n

    def energy(phi: np.ndarray) -> float:
        d = np.diff(np.concatenate([[0.0], phi]))
        return float(np.sum(d * d) / (2 * h))

    cons = [{"type": "eq", "fun": lambda p: [h * np.sum(np.cos(p)) - x, h * np.sum(np.sin(p)) - z]},
            {"type": "ineq", "fun": lambda p: h * np.cumsum(np.sin(p))}]
    guess = np.linspace(0.0, np.arctan2(z, x), n)
    return minimize(energy, guess, constraints=cons, method="SLSQP").fun


@pytest.mark.benchmark
def test_bench_theory_map() -> None:
    t0 = time.perf_counter()
    grid = compute_map(201, 101)
    t_map = time.perf_counter() - t0
    pts = np.count_nonzero(np.isfinite(grid.energy))
    sample = [(0.8, 0.1), (0.5, 0.3), (0.2, 0.5), (0.6, 0.05), (0.0, 0.6)]
    t0 = time.perf_counter()
    for x, z in sample:
        _minimize_point(x, z)
    per_point_base = (time.perf_counter() - t0) / len(sample)
    rate = pts / t_map
    print(f"\nmap 201x101: {t_map:.3f} s, {pts} solved points, {rate:.0f} points/s; "
          f"minimize baseline {per_point_base * 1e3:.1f} ms/point -> ratio {per_point_base * rate:.0f}x")
    assert t_map > 0
