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
from scipy.integrate import quad
from scipy.optimize import brentq

from flexflip_cli.mechanics.elastica import solve_grid, solve_point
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


# Next to flat with Z / √(1 − X) between √15 / 3 ≈ 1.291 and √2 the only admissible equilibrium
# is a free C under tension (the strip pulled); the solver once found none there.
@pytest.mark.parametrize(("x", "z"), [(0.9999, 0.012915), (1.0 - 1e-4, 0.0140), (1.0 - 1e-3, 1.35 * np.sqrt(1e-3)),
                                      (1.0 - 3e-5, 1.2925 * np.sqrt(3e-5)), (1.0 - 2e-4, 1.41 * np.sqrt(2e-4))],
                         ids=lambda v: f"{v:.6g}")
def test_the_pulled_c_next_to_flat_matches_a_discretised_minimisation(x: float, z: float) -> None:
    sol = solve_point(x, z)
    best = local_minima(x, z)[0]
    assert sol.branch == best.branch == "c_free"
    assert sol.energy == pytest.approx(best.energy, abs=10.0 * best.error + 1e-6 * best.energy + 1e-10)


def _small_deflection_energy(r: float) -> float:
    """U / (1 − X) of the clamped, moment-free C with Z / √(1 − X) = r, to leading order in 1 − X.

    w'''' + P w'' = 0, w(0) = w'(0) = w''(1) = 0, w(1) = Z, 1 − X = ½ ∫ w'², U = ½ ∫ w''²;
    P = k² (compression, 0 < k < π) or −k² (tension). The integrals by quadrature, k by brentq.
    """
    def slope(s: float, k: float) -> float:
        # cos k(1 − s) − cos k and cosh k − cosh k(1 − s) as products (no cancellation at small k).
        a = abs(k)
        if k > 0:
            return 2.0 * a * np.sin(a * (2.0 - s) / 2.0) * np.sin(a * s / 2.0)
        return 2.0 * a * np.sinh(a * (2.0 - s) / 2.0) * np.sinh(a * s / 2.0)

    def curvature(s: float, k: float) -> float:
        return k * k * np.sin(k * (1 - s)) if k > 0 else k * k * np.sinh(-k * (1 - s))

    def ratio(k: float) -> float:
        tip = quad(slope, 0.0, 1.0, args=(k,), epsabs=0, epsrel=1e-10)[0]
        return tip / np.sqrt(0.5 * quad(lambda s: slope(s, k) ** 2, 0.0, 1.0, epsabs=0, epsrel=1e-10)[0])

    k = brentq(lambda k: ratio(k) - r, -60.0, -1e-3) if r > ratio(-1e-3) else brentq(lambda k: ratio(k) - r, 1e-3, np.pi - 1e-6)
    bend = quad(lambda s: curvature(s, k) ** 2, 0.0, 1.0, epsabs=0, epsrel=1e-10)[0]
    stretch = quad(lambda s: slope(s, k) ** 2, 0.0, 1.0, epsabs=0, epsrel=1e-10)[0]
    return bend / stretch


def test_every_point_of_a_random_sample_of_the_band_next_to_flat_is_a_c() -> None:
    """Seeded random points with 1.2 < Z / √(1 − X) < 1.405, 1 − X from 1e-8 to 1e-3: each gets
    its equilibrium, the free C, with the small-deflection energy to O(1 − X)."""
    rng = np.random.default_rng(20261225)
    eps = 10.0 ** rng.uniform(-8.0, -3.0, 400)
    r = rng.uniform(1.2, 1.405, 400)
    g = solve_grid(1.0 - eps, r * np.sqrt(eps))
    assert list(np.flatnonzero(g.branch != "c_free")) == []
    for i in range(0, 400, 40):
        assert g.energy[i] / eps[i] == pytest.approx(_small_deflection_energy(r[i]), rel=200.0 * eps[i] + 1e-6)
