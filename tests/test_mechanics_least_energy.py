"""The least-energy choice against an independent discretised elastica, and the near-flat limits.

The reference (tests/discrete_elastica.py) is a chain of rigid segments minimised from many
generic starts under the same constraints (clamped flat at the origin, pinned at (X, Z) with no
moment, every node on or above the table); it shares no code with the closed-form solver.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from flexflip_cli.mechanics.elastica import solve_point
from tests.discrete_elastica import local_minima

# Clamped–pinned Euler load from tan β = β, solved here rather than taken from the module.
P_EULER = brentq(lambda b: np.tan(b) - b, 4.4, 4.6) ** 2


def _points() -> list[tuple[float, float]]:
    """Seeded random targets: the half disc, a band inside the rim, a neighbourhood of (1, 0)."""
    rng = np.random.default_rng(20261216)
    pts = []
    for _ in range(5):
        r, a = np.sqrt(rng.uniform(0.02, 0.85)), rng.uniform(0.0, np.pi)
        pts.append((r * np.cos(a), r * np.sin(a)))
    for _ in range(5):
        r, a = rng.uniform(0.95, 0.985), rng.uniform(0.0, np.pi)
        pts.append((r * np.cos(a), r * np.sin(a)))
    for _ in range(6):
        eps = 10.0 ** rng.uniform(-4.0, -1.5)
        pts.append((1.0 - eps, rng.uniform(0.0, 1.25) * np.sqrt(eps)))
    # Where the solver once returned a wrong shape (issue 13), and a C next to the S's fold.
    return pts + [(0.9999, 0.0), (1.0 - 1e-5, 3.69e-4), (0.999748, 0.018481), (0.3, 0.6), (0.3, 0.66)]


@pytest.mark.parametrize(("x", "z"), _points(), ids=lambda v: f"{v:.6g}")
def test_least_energy_shape_matches_a_discretised_minimisation(x: float, z: float) -> None:
    sol = solve_point(x, z)
    minima = local_minima(x, z)
    best = minima[0]
    tol = 10.0 * best.error + 1e-6 * best.energy + 1e-10
    assert sol.energy == pytest.approx(best.energy, abs=tol)
    if sol.branch != best.branch:
        # Only where two branches tie within the discretisation error can the label differ.
        assert any(m.branch == sol.branch and abs(m.energy - best.energy) < tol for m in minima)


@settings(max_examples=25, deadline=None)
@given(log_eps=st.floats(-8.0, -3.0))
def test_near_flat_limits_hold_for_every_small_compression(log_eps: float) -> None:
    x = 1.0 - 10.0**log_eps
    eps = 1.0 - x
    sol = solve_point(x, 0.0)
    assert sol.branch == "s_curve"
    assert sol.s_branch is not None and sol.s_branch.energy == pytest.approx(sol.energy)
    # U = P_E ε (1 + O(ε)), |F| = P_E (1 + O(ε)); rounding in 1 − X limits the smallest ε to ~1e-7.
    assert abs(sol.energy / eps - P_EULER) < 20.0 * eps + 1e-5
    assert abs(sol.force - P_EULER) < 20.0 * eps + 1e-5


@pytest.mark.parametrize("eps", [1.4e-5, 3e-5, 1e-4, 1.2e-4])
def test_the_issue_points_next_to_flat_give_the_s(eps: float) -> None:
    sol = solve_point(1.0 - eps, 0.0)
    assert sol.branch == "s_curve"
    assert sol.energy / eps == pytest.approx(P_EULER, rel=1e-3)
    assert sol.force == pytest.approx(P_EULER, rel=1e-3)
