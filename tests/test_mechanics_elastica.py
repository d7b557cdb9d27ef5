"""Elastica closed forms against an independent shooting solution, limits, branches, laws."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_bvp, solve_ivp
from scipy.optimize import brentq, root
from scipy.special import ellipj, ellipkm1, expit
from scipy.special import ellipeinc as scipy_ellipeinc

from flexflip_cli.mechanics.elastica import (
    BRANCHES,
    EULER_LOAD,
    DimensionalScale,
    ElasticaSolution,
    ellipeinc,
    is_reachable,
    jacobi,
    solve_grid,
    solve_point,
)


def _rhs(_s: float, y: np.ndarray, fx: float, fz: float) -> list[float]:
    x, z, phi, kappa, _u = y
    return [np.cos(phi), np.sin(phi), kappa, fx * np.sin(phi) - fz * np.cos(phi), 0.5 * kappa * kappa]


def _shoot(start: tuple[float, float], length: float, kappa0: float, fx: float, fz: float) -> np.ndarray:
    sol = solve_ivp(_rhs, (0.0, length), [start[0], 0.0, 0.0, kappa0, 0.0], args=(fx, fz),
                    method="DOP853", rtol=1e-13, atol=1e-14)
    return sol.y[:, -1]


def _reference(sol: ElasticaSolution) -> tuple[float, float, float, float]:
    """Energy, fx, fz, tip angle by shooting R_f φ'' = fx sin φ − fz cos φ from a perturbed guess."""
    a = sol.lift_off
    x, z = sol.shape(400)
    kappa0 = float(np.gradient(np.arctan2(np.gradient(z), np.gradient(x)), 1.0 / 399)[0])
    if sol.branch == "c_on_table":
        def resid(v: np.ndarray) -> list[float]:
            end = _shoot((v[0], 0.0), 1.0 - v[0], 0.0, v[1], v[2])
            return [end[0] - sol.x, end[1] - sol.z, end[3]]
        guess = np.array([a * 1.01, sol.fx * 1.01, sol.fz * 0.99])
        v = root(resid, guess, method="hybr", options={"xtol": 1e-14}).x
        end = _shoot((v[0], 0.0), 1.0 - v[0], 0.0, v[1], v[2])
        return end[4], v[1], v[2], np.degrees(end[2])

    def resid(v: np.ndarray) -> list[float]:
        end = _shoot((0.0, 0.0), 1.0, v[0], v[1], v[2])
        return [end[0] - sol.x, end[1] - sol.z, end[3]]
    guess = np.array([kappa0 * 1.01, sol.fx * 1.01, sol.fz * 0.99])
    v = root(resid, guess, method="hybr", options={"xtol": 1e-14}).x
    assert np.max(np.abs(resid(v))) < 1e-10
    end = _shoot((0.0, 0.0), 1.0, v[0], v[1], v[2])
    return end[4], v[1], v[2], np.degrees(end[2])


@pytest.mark.parametrize(
    ("x", "z", "branch"),
    [(0.9, 0.05, "s_curve"), (0.6, 0.1, "s_curve"), (0.7, 0.0, "s_curve"), (0.5, 0.4, "c_on_table"),
     (0.3, 0.3, "c_on_table"), (0.9, 0.38, "c_free"), (0.0, 0.5, "c_free"), (-0.5, 0.3, "c_free")],
)
def test_closed_form_matches_shooting(x: float, z: float, branch: str) -> None:
    sol = solve_point(x, z)
    assert sol.branch == branch
    energy, fx, fz, tip = _reference(sol)
    assert sol.energy == pytest.approx(energy, rel=1e-8, abs=1e-10)
    assert sol.fx == pytest.approx(fx, rel=1e-8, abs=1e-8)
    assert sol.fz == pytest.approx(fz, rel=1e-8, abs=1e-8)
    assert sol.tip_angle_deg == pytest.approx(tip, abs=1e-7)
    assert sol.force == pytest.approx(np.hypot(fx, fz), rel=1e-8)


def test_euler_load_is_the_clamped_pinned_root() -> None:
    beta = brentq(lambda b: np.sin(b) - b * np.cos(b), 4.0, 4.7)
    assert EULER_LOAD == pytest.approx(beta**2, rel=1e-12)
    assert EULER_LOAD == pytest.approx(20.1907, abs=1e-4)


@pytest.mark.parametrize("eps", [1e-3, 1e-5, 1e-7])
def test_near_flat_compression_tends_to_euler_load(eps: float) -> None:
    sol = solve_point(1.0 - eps, 0.0)
    assert sol.branch == "s_curve"
    # |F| = P_E (1 + O(ε)) and U = P_E ε (1 + O(ε)): the work of the Euler load.
    assert abs(sol.force - EULER_LOAD) < 20.0 * eps
    assert sol.energy / eps == pytest.approx(EULER_LOAD, rel=20.0 * eps)


def test_flat_point_and_outside() -> None:
    flat = solve_point(1.0, 0.0)
    assert (flat.branch, flat.energy, flat.force) == ("flat", 0.0, pytest.approx(EULER_LOAD))
    assert solve_point(0.9, 0.5).branch == "unreachable"
    assert solve_point(0.5, -0.1).branch == "unreachable"
    assert not is_reachable(0.9, 0.5) and is_reachable(1.0, 0.0) and is_reachable(0.2, 0.3)


@pytest.mark.parametrize(("x", "z_edge"), [(0.3, 0.07), (0.5, 0.22), (0.7, 0.27), (0.9, 0.20)])
def test_s_band_edge_where_design_quotes_it(x: float, z_edge: float) -> None:
    z = np.linspace(0.0, 0.4, 401)
    g = solve_grid(np.full_like(z, x), z)
    first_c = z[np.argmax(g.branch != "s_curve")]
    assert np.all(g.branch[z < first_c] == "s_curve")
    assert g.branch[z == first_c][0] == "c_on_table"
    assert abs(first_c - z_edge) < 0.02


def test_fold_of_the_s_branch_near_flat() -> None:
    eps = 1e-4
    ratios = np.array([0.70, 0.73, 0.733, 0.736, 0.74, 0.8])
    g = solve_grid(np.full(ratios.size, 1.0 - eps), np.sqrt(eps / ratios))
    assert np.array_equal(np.isfinite(g.s_energy), ratios > 0.7345)


def test_force_is_the_energy_gradient() -> None:
    pts = [(0.8, 0.1), (0.4, 0.4), (0.2, 0.7)]
    h = 1e-5
    for x, z in pts:
        sol = solve_point(x, z)
        ex = (solve_point(x + h, z).energy - solve_point(x - h, z).energy) / (2 * h)
        ez = (solve_point(x, z + h).energy - solve_point(x, z - h).energy) / (2 * h)
        assert (sol.fx, sol.fz) == (pytest.approx(ex, rel=1e-5), pytest.approx(ez, rel=1e-5))


def test_mu_min_is_tangential_over_normal() -> None:
    sol = solve_point(0.6, 0.15)
    phi = np.radians(sol.tip_angle_deg)
    t = sol.fx * np.cos(phi) + sol.fz * np.sin(phi)
    nrm = -sol.fx * np.sin(phi) + sol.fz * np.cos(phi)
    assert sol.mu_min == pytest.approx(abs(t) / abs(nrm), rel=1e-10)


def test_s_from_flat_follows_the_least_energy_s_in_the_band() -> None:
    g = solve_grid(np.array([0.8, 0.5]), np.array([0.05, 0.4]))
    assert g.branch[0] == "s_curve" and g.s_energy[0] == pytest.approx(g.energy[0])
    # Above the band the S from flat still exists but costs more than the C on the table.
    assert g.branch[1] == "c_on_table" and g.s_energy[1] > g.energy[1]
    s = g.at(1).s_shape(200)
    assert s is not None and s[1].min() >= -1e-12 and np.hypot(s[0][-1] - 0.5, s[1][-1] - 0.4) < 1e-9


def test_grid_shape_and_dimensional_scale() -> None:
    x, z = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(0, 1, 3), indexing="ij")
    g = solve_grid(x, z)
    assert g.energy.shape == (5, 3) and g.branch.shape == (5, 3)
    assert g.branch[4, 0] == "flat" and g.branch[0, 2] == "unreachable"
    scale = DimensionalScale.from_bending_stiffness(125.0, 0.3, 50.0)
    assert scale.rigidity_n_mm2 == pytest.approx(15.0)
    assert scale.energy_n_mm(2.0) == pytest.approx(2.0 * 15.0 / 125.0)
    assert scale.force_n(EULER_LOAD) == pytest.approx(EULER_LOAD * 15.0 / 125.0**2)
    gm = scale.solve_grid_mm(np.array([100.0]), np.array([10.0]))
    assert gm.energy[0] == pytest.approx(solve_point(0.8, 0.08).energy)


@settings(max_examples=40, deadline=None)
@given(r=st.floats(0.05, 0.99), a=st.floats(0.0, np.pi))
def test_shape_laws(r: float, a: float) -> None:
    x, z = r * np.cos(a), r * np.sin(a)
    sol = solve_point(x, z)
    assert sol.branch in ("s_curve", "c_on_table", "c_free")
    assert sol.energy >= 0.0 and sol.mu_min >= 0.0 and sol.force > 0.0
    xs, zs = sol.shape(4001)
    assert (xs[0], zs[0]) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-12))
    assert np.hypot(xs[-1] - x, zs[-1] - z) < 1e-9
    assert np.sum(np.hypot(np.diff(xs), np.diff(zs))) == pytest.approx(1.0, abs=1e-4)
    assert zs.min() >= -1e-9
    assert sol.above_table == (sol.branch != "c_on_table")


def _collocation(sol: ElasticaSolution, n: int = 2001) -> tuple[float, float, float, float]:
    """Energy, fx, fz, tip angle from scipy's solve_bvp (collocation), started from the shape.

    Shooting cannot follow a taut strip (its sensitivity grows like e^√P); collocation can.
    """
    s = np.linspace(0.0, 1.0, n)
    x, z = sol.shape(n)
    phi = np.unwrap(np.arctan2(np.gradient(z, s), np.gradient(x, s)))

    def rhs(_t: np.ndarray, y: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.vstack([np.cos(y[2]), np.sin(y[2]), y[3], p[0] * np.sin(y[2]) - p[1] * np.cos(y[2]), 0.5 * y[3] ** 2])

    def bc(ya: np.ndarray, yb: np.ndarray, _p: np.ndarray) -> np.ndarray:
        return np.array([ya[0], ya[1], ya[2], yb[3], yb[0] - sol.x, yb[1] - sol.z, ya[4]])

    y0 = np.vstack([x, z, phi, np.gradient(phi, s), np.zeros(n)])
    # Residual tolerance 1e-8 already puts energy, force and tip angle within ~1e-11 (relative) of
    # the finer 1e-10 solution, two decades inside the checks below, at a tenth of the time.
    res = solve_bvp(rhs, bc, s, y0, p=[sol.fx * 1.001, sol.fz * 0.999], tol=1e-8, bc_tol=1e-12, max_nodes=100000)
    assert np.max(np.abs(bc(res.y[:, 0], res.y[:, -1], res.p))) < 1e-9
    return float(res.y[4, -1]), float(res.p[0]), float(res.p[1]), float(np.degrees(res.y[2, -1]))


@pytest.mark.parametrize(("x", "z"), [pytest.param(-0.11, 0.97, marks=pytest.mark.slow),
                                      pytest.param(0.6, 0.79, marks=pytest.mark.slow), (0.99, 0.14), (0.83, 0.51),
                                      pytest.param(-0.9, 0.4, marks=pytest.mark.slow),
                                      pytest.param(0.86, 0.51, marks=pytest.mark.slow)])
def test_taut_strips_match_collocation(x: float, z: float) -> None:
    """Near the circle 1 − m falls below double precision (ν from 27 to 475 here)."""
    sol = solve_point(x, z)
    assert sol.branch == "c_free"
    energy, fx, fz, tip = _collocation(sol)
    assert sol.energy == pytest.approx(energy, rel=1e-9)
    assert sol.force == pytest.approx(np.hypot(fx, fz), rel=1e-9)
    assert sol.tip_angle_deg == pytest.approx(tip, abs=1e-7)
    phi = np.radians(sol.tip_angle_deg)
    tangential, normal = fx * np.cos(phi) + fz * np.sin(phi), -fx * np.sin(phi) + fz * np.cos(phi)
    # μ_min ~ e^ν is set by an angle far below the tip angle's precision: compare 1 / μ_min.
    assert 1.0 / sol.mu_min == pytest.approx(abs(normal) / abs(tangential), abs=1e-9)


@pytest.mark.slow
def test_the_shipped_unit_disc_tables_are_the_solved_ones() -> None:
    """flexflip_cli/mechanics/unit_disc.npz, which every mechanics trial interpolates, is what the
    elastica gives now (if this fails after a change to the elastica: python -m flexflip_cli.mechanics.unit_disc):
    the coarse grid and its refined cells in full, the fine patches of a random sample of them."""
    from flexflip_cli.mechanics import unit_disc

    shipped = unit_disc.shipped_tables()
    assert shipped is not None, "unit_disc.npz is missing or was made by other code: regenerate it"
    coarse = unit_disc.solve_coarse()
    for key in ("nu", "energy"):
        assert shipped[key].shape == (unit_disc.AXIS.size, unit_disc.AXIS.size)
        np.testing.assert_allclose(shipped[key], coarse[key], rtol=1e-12, atol=0.0)
    np.testing.assert_array_equal(shipped["cells"], coarse["cells"])
    pick = np.random.default_rng(5).choice(len(coarse["cells"]), size=12, replace=False)
    fine = unit_disc.solve_patches(coarse["cells"][pick])
    px, pz = unit_disc.patch_nodes(coarse["cells"][pick])
    reachable = px**2 + pz**2 < 1.0  # beyond the rim a patch holds filled-in values
    for key in ("nu_patches", "energy_patches"):
        got, want = shipped[key][pick][reachable], fine[key][reachable]
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6 * float(np.max(np.abs(want))))
    mu, energy = unit_disc.unit_disc_tables()
    assert mu([[2.0, 0.0]])[0] == 1e6 and energy([[2.0, 0.0]])[0] == 0.0
    assert mu([[0.8, 0.6]])[0] == 1e6 and energy([[0.6, 0.8]])[0] == 0.0  # on the rim: unreachable


def test_the_simulators_tables_give_the_direct_solvers_verdicts() -> None:
    """At random points of the quarter disc (a sample the tables were not built from) the
    interpolated μ_min and energy fall on the same side as the direct solve's of every friction
    coefficient and flip energy tried, at ≥ 99.9 % of points. (The 81 × 81 grid alone, before its
    cells were refined where branches meet, missed 0.4 %.)"""
    from flexflip_cli.mechanics.unit_disc import unit_disc_tables

    rng = np.random.default_rng(20261225)
    x, z = rng.uniform(0.0, 1.0, 9000), rng.uniform(0.0, 1.0, 9000)
    x, z = x[x * x + z * z < 1.0], z[x * x + z * z < 1.0]
    g = solve_grid(x, z)
    has_s = np.isfinite(g.s_mu_min)
    mu = np.where(has_s, g.s_mu_min, g.mu_min)
    energy = np.where(has_s, g.s_energy, g.energy)
    mu_t, energy_t = (f(np.column_stack([x, z])) for f in unit_disc_tables())
    for friction in (1.0, 2.0, 4.0):
        assert np.mean((mu_t > friction) == (mu > friction)) >= 0.999, friction
    for flip in (1.0, 5.0, 20.0):
        assert np.mean((energy_t > flip) == (energy > flip)) >= 0.999, flip
    # Away from the branch boundaries the values themselves agree closely.
    assert np.median(np.abs(energy_t / energy - 1.0)) < 1e-3


@pytest.mark.slow
def test_every_point_of_the_map_resolves() -> None:
    x, z = np.meshgrid(np.linspace(-1.0, 1.0, 201), np.linspace(0.0, 1.0, 101), indexing="ij")
    g = solve_grid(x, z)
    reachable = (np.hypot(x, z) < 1.0) | ((x == 1.0) & (z == 0.0))
    assert not np.any(g.branch_code == BRANCHES.index("unresolved"))
    assert np.array_equal(g.branch != "unreachable", reachable)
    assert np.all(np.isfinite(g.energy[reachable])) and np.all(g.energy[reachable] >= 0.0)


@settings(max_examples=60, deadline=None)
@given(u=st.floats(-30.0, 30.0), log_m1=st.floats(-300.0, -0.5))
@example(u=9.0, log_m1=-14.0)  # am good to ~3e-14 there: a 1e-6 difference step amplified that
def test_jacobi_functions_keep_their_laws_as_m_tends_to_one(u: float, log_m1: float) -> None:
    m1 = 10.0**log_m1
    m = 1.0 - m1
    big_k = float(ellipkm1(m1))
    sn, cn, dn, am = (float(v) for v in jacobi(u, m, m1))
    assert sn * sn + cn * cn == pytest.approx(1.0, abs=1e-14)
    assert sn == pytest.approx(np.sin(am), abs=1e-15)
    # d am / du = dn, by a central difference (its truncation error h² dn'' / 6 stays below 1e-8).
    h = 1e-4
    dam = (float(jacobi(u + h, m, m1)[3]) - float(jacobi(u - h, m, m1)[3])) / (2 * h)
    assert dam == pytest.approx(dn, abs=2e-8)
    # sn(K − u) = cd(u) wherever cd is well conditioned (u well away from ±K).
    if abs(u) < big_k - 20.0:
        assert float(jacobi(big_k - u, m, m1)[0]) == pytest.approx(cn / dn, abs=1e-12)
    if m1 > 1e-3:
        # Two implementations agree to the rounding an argument of |u| ≤ 30 carries (≈ |u| · 2.2e-16
        # per step): 1e-14 was tighter than that, and failed at u = 29.4 by 1.1e-14.
        ref = ellipj(u, m)
        assert (sn, cn, dn) == (pytest.approx(ref[0], abs=5e-14), pytest.approx(ref[1], abs=5e-14),
                                pytest.approx(ref[2], abs=5e-14))


def test_incomplete_e_matches_scipy_and_its_derivative_near_m_one() -> None:
    rng = np.random.default_rng(7)
    phi, m = rng.uniform(-4.0, 4.0, 20000), rng.uniform(0.0, 0.999, 20000)
    assert np.max(np.abs(ellipeinc(phi, m) - scipy_ellipeinc(phi, m))) < 1e-13
    # dE/dφ = √(1 − m sin²φ) = √(m1 + m cos²φ), with 1 − m far below double precision.
    nu = np.array([20.0, 60.0, 200.0])
    m, m1 = expit(2 * nu), expit(-2 * nu)
    for p in (0.3, 1.2, 1.5707, 2.0):
        h = 1e-6
        d = (ellipeinc(p + h, m, m1) - ellipeinc(p - h, m, m1)) / (2 * h)
        assert d == pytest.approx(np.sqrt(m1 + m * np.cos(p) ** 2), abs=1e-8)


@pytest.mark.slow
def test_the_fast_table_check_of_an_s_agrees_with_sampling_the_shape() -> None:
    """Where the tangent swings within ±π the S's lowest point is an end; elsewhere it is sampled.

    Candidates end on or above the table (they are solved for targets with Z ≥ 0), so only such
    shapes are drawn. A check on the wrong angle once let 1.3 % of them through the table.
    """
    from flexflip_cli.mechanics.elastica import _admissible_s, _unit_curve

    rng = np.random.default_rng(11)
    nu, q = rng.uniform(-6.0, 4.0, 4000), rng.uniform(-2.999, -1.001, 4000)
    _, zd = _unit_curve(nu[:, None], q[:, None], np.linspace(0.0, 1.0, 801)[None, :])
    above = -zd[:, -1] >= 0.0
    nu, q, z_up = nu[above], q[above], -zd[above]
    sampled = np.min(z_up, axis=1) >= -1e-9
    assert 0.05 < 1.0 - sampled.mean() < 0.5
    assert np.array_equal(_admissible_s(nu, q), sampled)


@pytest.mark.parametrize("log_m1", [-6.5, -10.0, -14.0, -18.0, -24.0, -29.9, -40.0, -120.0])
def test_jacobi_functions_match_arbitrary_precision_near_m_one(log_m1: float) -> None:
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 40
    m1 = 10.0**log_m1
    big_k = float(ellipkm1(m1))
    exact_m = 1 - mpmath.mpf(m1)
    for u in np.linspace(-big_k + 0.01, big_k - 0.01, 17):
        sn, cn, dn, am = (float(v) for v in jacobi(u, 1.0 - m1, m1))
        sn_ref = mpmath.ellipfun("sn", u, m=exact_m)
        assert abs(am - float(mpmath.asin(sn_ref))) < 1e-12
        assert abs(cn - float(mpmath.ellipfun("cn", u, m=exact_m))) < 1e-12
        assert abs(dn - float(mpmath.ellipfun("dn", u, m=exact_m))) < 1e-12
