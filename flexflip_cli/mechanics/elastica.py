"""Planar elastica of the flexed strip: clamped flat at finger #1, pinned moment-free at finger #2.

Non-dimensional units: strip length L = 1 and flexural rigidity R_f = 1, so energies are in
R_f / L, forces in R_f / L² and positions in L. `DimensionalScale` converts to mm, N and N·mm.

Conventions. Arc length s runs from finger #1 (the origin, tangent along +X) to finger #2 at
(X, Z); φ(s) is the tangent angle from +X towards +Z. (fx, fz) is the force finger #2 exerts
on the strip, so that R_f φ'' = fx sin φ − fz cos φ and (fx, fz) = ∇U(X, Z). With the force
written as −P (cos ψ, sin ψ) and θ = φ − ψ, the equation is the pendulum θ'' = −P sin θ, solved
by sin(θ/2) = k sn(√P s + u0 | k²): a "unit" shape is fixed by θ0 = 2 arcsin k (the tangent
angle to the force line at an inflection) and q = u0 / K(k²). The moment-free tip is an
inflection, u1 = K; q ∈ (−1, 1) is a C curving up with no inflection inside, q ∈ (−3, −1) an S
starting downwards (its mirror z → −z is the upward S a strip pushed from flat follows).

Branches (least-energy *admissible* shape, z(s) ≥ 0):
- ``s_curve``: the upward S (one inflection inside, bulging up near finger #1);
- ``c_on_table``: lies on the table over [0, a], lifts off with zero curvature at a, then a
  moment-free half-wave (q = −1) of length 1 − a up to finger #2;
- ``c_free``: a C free of the table (curvature at the clamp > 0, no inflection inside);
- ``flat``: the point (1, 0) itself; ``unreachable``: x² + z² ≥ 1 (other than (1, 0)) or z < 0.
The downward S (the mirror image) has less energy for small Z > 0 but passes through the table,
so it is never returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.spatial import cKDTree
from scipy.special import ellipe, ellipj, ellipk, elliprd, elliprf, expit

BRANCHES: tuple[str, ...] = ("unreachable", "flat", "s_curve", "c_on_table", "c_free", "unresolved")
_UNREACHABLE, _FLAT, _S, _CT, _CF, _UNRESOLVED = range(6)

# Clamped–pinned Euler load (tan β = β, β = 4.4934...): the force at the flat limit.
EULER_LOAD: float = float(brentq(lambda b: np.tan(b) - b, 4.4, 4.6)) ** 2

# ν = log tan(θ0/2) range: θ0 from ~1e-5 rad (nearly flat) to 1 − m ≈ 1e-15 (taut strip, K ≈ 19).
_NU_MIN, _NU_MAX = -10.0, 17.0
_STARTS = 3
_NEIGHBOURS = 32
_START_RADIUS = 0.05
# S shapes beyond θ0 ≈ 176° are self-crossing loops; their samples would crowd the starts.
_NU_MAX_S = 4.0
# Finite-difference steps in ν and q: large enough to see 1 − X ∝ k² at the smallest k.
_H_NU, _H_Q = 1e-6, 1e-7
_TOL = 1e-13
_ACCEPT = 1e-10


@dataclass(frozen=True)
class _Unit:
    """Tip of a unit-length clamped shape (θ0, q) and its mechanics, all arrays."""

    x: np.ndarray
    z: np.ndarray
    energy: np.ndarray
    fx: np.ndarray
    fz: np.ndarray
    tip_angle: np.ndarray


def ellipeinc(phi: np.ndarray, m: np.ndarray) -> np.ndarray:
    """E(φ | m), the incomplete elliptic integral of the second kind, from Carlson's forms.

    scipy.special.ellipeinc returns wrong values at isolated arguments (e.g. φ = 1.2463919815389,
    m = 0.8261147659850 gives 1.087 instead of 1.015), which broke shapes at single points; the
    Carlson symmetric forms R_F, R_D are exact there. E is extended beyond |φ| ≤ π/2 by its
    quasi-periodicity E(φ + jπ) = E(φ) + 2j E(m).
    """
    phi, m = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(m, dtype=float))
    j = np.round(phi / np.pi)
    r = phi - j * np.pi
    sn, cn = np.sin(r), np.cos(r)
    x, y = cn * cn, 1.0 - m * sn * sn
    local = sn * elliprf(x, y, 1.0) - m * sn**3 * elliprd(x, y, 1.0) / 3.0
    return local + 2.0 * j * ellipe(m)


def _modulus(nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """m = k² and 1 − m for ν = log tan(θ0 / 2); ν stretches both the flat and the taut limit."""
    return expit(2.0 * nu), expit(-2.0 * nu)


def _theta0(nu: np.ndarray) -> np.ndarray:
    """θ0 (rad) from ν."""
    return 2.0 * np.arctan(np.exp(nu))


def _unit(nu: np.ndarray, q: np.ndarray) -> _Unit:
    """Closed form of the unit shape clamped flat at the origin with its tip an inflection."""
    m, m1 = _modulus(nu)
    k = np.sqrt(m)
    big_k = ellipk(m)
    u0 = q * big_k
    lam = (1.0 - q) * big_k
    sn0, cn0, _, ph0 = ellipj(u0, m)
    de = ellipe(m) - ellipeinc(ph0, m)
    psi = -2.0 * np.arcsin(k * sn0)
    along = (2.0 * de - lam) / lam
    across = 2.0 * k * cn0 / lam
    c, s = np.cos(psi), np.sin(psi)
    p = lam * lam
    return _Unit(
        x=along * c - across * s,
        z=along * s + across * c,
        energy=2.0 * lam * (de - m1 * lam),
        fx=-p * c,
        fz=-p * s,
        tip_angle=_theta0(nu) + psi,
    )


def _unit_curve(nu: float, q: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of the unit shape (ν, q) at arc-length fractions s ∈ [0, 1] (s may be 2-D)."""
    m, _ = _modulus(np.asarray(nu, dtype=float))
    k = np.sqrt(m)
    big_k = ellipk(m)
    u0 = q * big_k
    lam = (1.0 - q) * big_k
    sn0, cn0, _, ph0 = ellipj(u0, m)
    sn, cn, _, ph = ellipj(u0 + lam * s, m)
    along = (2.0 * (ellipeinc(ph, m) - ellipeinc(ph0, m)) - lam * s) / lam
    across = 2.0 * k * (cn0 - cn) / lam
    psi = -2.0 * np.arcsin(k * sn0)
    c, si = np.cos(psi), np.sin(psi)
    return along * c - across * si, along * si + across * c


@dataclass(frozen=True)
class _Family:
    """Dense samples of one clamped family, with the orientation sheet of each sample."""

    q_lo: float
    q_hi: float
    nu: np.ndarray
    q: np.ndarray
    energy: np.ndarray
    trees: tuple[tuple[cKDTree, np.ndarray], ...]


def _sample_family(q_lo: float, q_hi: float, nu_max: float = _NU_MAX) -> _Family:
    """Sample (ν, q) densely; split by the sign of the Jacobian of (ν, q) → (X, Z)."""
    nu = np.linspace(_NU_MIN, nu_max, 241)
    q = np.linspace(q_lo, q_hi, 202)[1:-1]
    nn, qq = np.meshgrid(nu, q, indexing="ij")
    u = _unit(nn, qq)
    dx_n, dx_q = np.gradient(u.x, nu, q)
    dz_n, dz_q = np.gradient(u.z, nu, q)
    det = dx_n * dz_q - dx_q * dz_n
    pts = np.column_stack([u.x.ravel(), u.z.ravel()])
    trees = []
    for sign in (1.0, -1.0):
        idx = np.flatnonzero(np.sign(det.ravel()) == sign)
        trees.append((cKDTree(pts[idx]), idx))
    return _Family(q_lo, q_hi, nn.ravel(), qq.ravel(), u.energy.ravel(), tuple(trees))


def _jacobian_det(nu: np.ndarray, q: np.ndarray, u: _Unit) -> np.ndarray:
    """det ∂(X, Z)/∂(ν, q) by forward differences (its sign names the sheet)."""
    un, uq = _unit(nu + _H_NU, q), _unit(nu, q + _H_Q)
    return ((un.x - u.x) * (uq.z - u.z) - (uq.x - u.x) * (un.z - u.z)) / (_H_NU * _H_Q)


def _newton(
    fam: _Family, nu: np.ndarray, q: np.ndarray, xt: np.ndarray, zt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised Newton on (ν, q) for tip(ν, q) = (xt, zt); returns ν, q, converged."""
    nu, q = nu.copy(), q.copy()
    q_lo, q_hi = fam.q_lo + 1e-12, fam.q_hi - 1e-12
    active = np.arange(nu.size)
    for it in range(25):
        n_a, q_a = nu[active], q[active]
        u = _unit(n_a, q_a)
        rx, rz = u.x - xt[active], u.z - zt[active]
        res = np.hypot(rx, rz)
        # Converged, or (after a dozen steps) not converging from this start: stop iterating it.
        keep = (res >= _TOL) & ((it < 12) | (res < 1e-6))
        active, n_a, q_a, rx, rz = active[keep], n_a[keep], q_a[keep], rx[keep], rz[keep]
        if active.size == 0:
            break
        x0, z0 = u.x[keep], u.z[keep]
        un, uq = _unit(n_a + _H_NU, q_a), _unit(n_a, q_a + _H_Q)
        a11, a21 = (un.x - x0) / _H_NU, (un.z - z0) / _H_NU
        a12, a22 = (uq.x - x0) / _H_Q, (uq.z - z0) / _H_Q
        det = a11 * a22 - a12 * a21
        with np.errstate(divide="ignore", invalid="ignore"):
            dn = -(a22 * rx - a12 * rz) / det
            dq = -(-a21 * rx + a11 * rz) / det
        bad = ~np.isfinite(dn) | ~np.isfinite(dq)
        dn[bad], dq[bad] = 0.0, 0.0
        # Damped steps keep an iterate near the sheet it started on.
        scale = np.minimum(1.0, 1.0 / np.maximum(np.maximum(np.abs(dn), 4.0 * np.abs(dq)), 1e-300))
        nu[active] = np.clip(n_a + scale * dn, _NU_MIN - 3.0, _NU_MAX + 1.0)
        q[active] = np.clip(q_a + scale * dq, q_lo, q_hi)
    u = _unit(nu, q)
    res = np.hypot(u.x - xt, u.z - zt)
    return nu, q, res < _ACCEPT


def _solve_family(fam: _Family, xt: np.ndarray, zt: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Newton from nearby samples of each orientation sheet, lowest energy first; (ν, q, ok) per sheet.

    Samples are uneven in (X, Z) (self-crossing loops of large θ0 pass everywhere), so the
    nearest sample is a poor start; the least-energy samples among the near ones lead to the
    least-energy equilibrium of the sheet, which is the one that matters.
    """
    pts = np.column_stack([xt, zt])
    out = []
    for tree, idx in fam.trees:
        dist, j = tree.query(pts, k=_NEIGHBOURS, distance_upper_bound=_START_RADIUS)
        j = np.minimum(j, idx.size - 1)
        e = np.where(np.isfinite(dist), fam.energy[idx[j]], np.inf)
        order = np.argsort(e, axis=1)
        j = np.take_along_axis(j, order, axis=1)
        nu, q = np.full(xt.size, np.nan), np.full(xt.size, np.nan)
        ok = np.zeros(xt.size, dtype=bool)
        for attempt in range(_STARTS):
            # No sample near the target (taut states with 1 − m below double precision): skip.
            todo = np.flatnonzero(~ok & np.isfinite(e[np.arange(xt.size), order[:, attempt]]))
            if todo.size == 0:
                break
            start = idx[j[todo, attempt]]
            nu[todo], q[todo], ok[todo] = _newton(fam, fam.nu[start], fam.q[start], xt[todo], zt[todo])
        out.append((nu, q, ok))
    return out


def _chord_angle(nu: np.ndarray) -> np.ndarray:
    """Direction of (cx − 1, cz) for the lifted-off half-wave of unit length (C on the table)."""
    u = _unit(nu, np.full_like(nu, -1.0))
    # The chord turns from π/2 (θ0 → 0) to π (the closed loop); keep the angle in (0, 2π).
    return np.mod(np.arctan2(u.z, u.x - 1.0), 2.0 * np.pi)


def _loop_nu() -> float:
    """ν at which the half-wave's chord vanishes (2E/K = 1): the C on the table closes a loop."""
    def chord(nu: float) -> float:
        m = float(expit(2.0 * nu))
        return 2.0 * ellipe(m) / ellipk(m) - 1.0

    return float(brentq(chord, 0.0, 3.0, xtol=1e-15))


def _solve_on_table(xt: np.ndarray, zt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C on the table: ν from the chord direction, then the lifted length ℓ; returns ν, ℓ, ok."""
    nu_loop = _loop_nu()
    table = np.linspace(_NU_MIN, nu_loop - 1e-9, 3001)
    gam = _chord_angle(table)
    target = np.arctan2(zt, xt - 1.0)
    nu = np.interp(target, gam, table)
    h = 1e-7
    for _ in range(6):
        g = _chord_angle(nu)
        dg = (_chord_angle(nu + h) - g) / h
        nu = np.clip(nu - (g - target) / dg, _NU_MIN - 3.0, nu_loop)
    u = _unit(nu, np.full_like(nu, -1.0))
    ell = np.hypot(xt - 1.0, zt) / np.hypot(u.x - 1.0, u.z)
    ok = (np.abs(_chord_angle(nu) - target) < 1e-11) & (ell <= 1.0)
    return nu, ell, ok


def _admissible_s(nu: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether the upward S (mirror of (ν, q)) keeps z ≥ 0; sampled where the angle bound fails."""
    theta0 = _theta0(nu)
    psi = _unit(nu, q).tip_angle - nu
    # Upward S: φ rises from 0 to θ0 − ψ, then falls to −(θ0 + ψ); within ±π z has its
    # minimum at an end, so only larger swings need the sampled check.
    ok = (nu - psi <= np.pi) & (nu + psi <= np.pi)
    bad = np.flatnonzero(~ok)
    if bad.size:
        s = np.linspace(0.0, 1.0, 257)[None, :]
        _, zd = _unit_curve(nu[bad, None], q[bad, None], s)
        ok[bad] = np.min(-zd, axis=1) >= -1e-12
    return ok


@dataclass(frozen=True)
class ElasticaGrid:
    """Solutions over a grid of (x, z) in units of L; arrays share the broadcast target shape.

    `branch_code` indexes `BRANCHES`. `s_*` arrays hold the upward S followed from the flat state
    (NaN where that branch does not reach), whatever shape has least admissible energy.
    """

    x: np.ndarray
    z: np.ndarray
    branch_code: np.ndarray
    energy: np.ndarray
    fx: np.ndarray
    fz: np.ndarray
    force: np.ndarray
    mu_min: np.ndarray
    tip_angle_deg: np.ndarray
    above_table: np.ndarray
    lift_off: np.ndarray
    nu: np.ndarray
    q: np.ndarray
    s_energy: np.ndarray
    s_fx: np.ndarray
    s_fz: np.ndarray
    s_force: np.ndarray
    s_mu_min: np.ndarray
    s_tip_angle_deg: np.ndarray
    s_nu: np.ndarray
    s_q: np.ndarray

    @property
    def branch(self) -> np.ndarray:
        """Branch names as a string array."""
        return np.asarray(BRANCHES, dtype=object)[self.branch_code]

    def at(self, index: tuple[int, ...] | int) -> ElasticaSolution:
        """The solution at one grid index."""
        def f(a: np.ndarray) -> float:
            return float(a[index])

        s_branch = None
        if np.isfinite(self.s_energy[index]):
            s_branch = SBranch(
                f(self.s_energy), f(self.s_fx), f(self.s_fz), f(self.s_force), f(self.s_mu_min),
                f(self.s_tip_angle_deg), f(self.s_nu), f(self.s_q),
            )
        return ElasticaSolution(
            x=f(self.x), z=f(self.z), branch=BRANCHES[int(self.branch_code[index])],
            energy=f(self.energy), fx=f(self.fx), fz=f(self.fz), force=f(self.force),
            mu_min=f(self.mu_min), tip_angle_deg=f(self.tip_angle_deg),
            above_table=bool(self.above_table[index]), lift_off=f(self.lift_off),
            nu=f(self.nu), q=f(self.q), s_branch=s_branch,
        )


@dataclass(frozen=True)
class SBranch:
    """The upward S followed from the flat state at one point (units of L, R_f)."""

    energy: float
    fx: float
    fz: float
    force: float
    mu_min: float
    tip_angle_deg: float
    nu: float
    q: float


@dataclass(frozen=True)
class ElasticaSolution:
    """Least-energy admissible shape ending at (x, z) (units of L); energy in R_f/L, force R_f/L².

    `above_table` is False when part of the strip rests on the table (`c_on_table`); `lift_off`
    is the length lying on the table; (ν, q) fix the free part's shape (see the module text).
    """

    x: float
    z: float
    branch: str
    energy: float
    fx: float
    fz: float
    force: float
    mu_min: float
    tip_angle_deg: float
    above_table: bool
    lift_off: float
    nu: float
    q: float
    s_branch: SBranch | None

    def shape(self, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
        """n points (x, z) along the strip from finger #1 to finger #2, in units of L."""
        s = np.linspace(0.0, 1.0, n)
        if self.branch == "flat":
            return s, np.zeros(n)
        if self.branch == "unreachable":
            return np.full(n, np.nan), np.full(n, np.nan)
        if self.branch == "s_curve":
            x, zd = _unit_curve(self.nu, self.q, s)
            return x, -zd
        if self.branch == "c_free":
            return _unit_curve(self.nu, self.q, s)
        a = self.lift_off
        ell = 1.0 - a
        x, z = s.copy(), np.zeros(n)
        up = s > a
        xu, zu = _unit_curve(self.nu, -1.0, (s[up] - a) / ell)
        x[up], z[up] = a + ell * xu, ell * zu
        return x, z

    def s_shape(self, n: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
        """The upward S followed from flat (None where it does not reach this point)."""
        if self.s_branch is None:
            return None
        x, zd = _unit_curve(self.s_branch.nu, self.s_branch.q, np.linspace(0.0, 1.0, n))
        return x, -zd


def _mu(nu: np.ndarray) -> np.ndarray:
    """|tangential| / |normal| of the tip force, |cot θ0|: the force line makes θ0 with the tangent."""
    m, m1 = _modulus(nu)
    with np.errstate(divide="ignore"):
        return np.abs(m1 - m) / (2.0 * np.sqrt(m * m1))


@dataclass(frozen=True)
class _Pick:
    """The running least-energy candidate per target."""

    energy: np.ndarray
    code: np.ndarray
    nu: np.ndarray
    q: np.ndarray
    ell: np.ndarray

    def offer(self, energy: np.ndarray, code: int, nu: np.ndarray, q: np.ndarray | float, ell: np.ndarray | float) -> None:
        better = energy < self.energy
        self.energy[better] = energy[better]
        self.code[better] = code
        self.nu[better] = nu[better]
        self.q[better] = np.broadcast_to(q, nu.shape)[better]
        self.ell[better] = np.broadcast_to(ell, nu.shape)[better]


def solve_grid(x: np.ndarray | float, z: np.ndarray | float) -> ElasticaGrid:
    """Least-energy admissible shapes (and the S from flat) for every (x, z), units of L."""
    xb, zb = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
    shape = xb.shape
    xf, zf = xb.ravel(), zb.ravel()
    n = xf.size
    flat = (xf == 1.0) & (zf == 0.0)
    inside = (np.hypot(xf, zf) < 1.0) & (zf >= 0.0) & ~flat
    ii = np.flatnonzero(inside)
    xt, zt = xf[ii], zf[ii]
    m = ii.size
    pick = _Pick(np.full(m, np.inf), np.full(m, _UNRESOLVED, dtype=np.int8), np.full(m, np.nan), np.full(m, np.nan), np.ones(m))

    nu_t, ell_t, ok_t = _solve_on_table(xt, zt)
    pick.offer(np.where(ok_t, _unit(nu_t, np.full(m, -1.0)).energy / ell_t, np.inf), _CT, nu_t, -1.0, ell_t)
    for nu_c, q_c, ok_c in _solve_family(_sample_family(-1.0, 1.0), xt, zt):
        pick.offer(np.where(ok_c, _unit(nu_c, q_c).energy, np.inf), _CF, nu_c, q_c, 1.0)

    # Upward S: the downward-starting S family at the mirrored target. The sheet that holds the
    # flat state is the orientation of that family near k → 0 between the fold and Z = 0.
    probe_nu, probe_q = np.array([-7.0]), np.array([-2.3])
    flat_sign = np.sign(_jacobian_det(probe_nu, probe_q, _unit(probe_nu, probe_q)))[0]
    s_e = np.full(m, np.inf)
    s_nu, s_q = np.full(m, np.nan), np.full(m, np.nan)
    for nu_s, q_s, ok_s in _solve_family(_sample_family(-3.0, -1.0, _NU_MAX_S), xt, -zt):
        u = _unit(nu_s, q_s)
        e = np.where(ok_s, u.energy, np.inf)
        # Only candidates that could win or that lie on the branch from flat need the z ≥ 0 check.
        on_flat = ok_s & (np.sign(_jacobian_det(nu_s, q_s, u)) == flat_sign)
        need = np.flatnonzero(np.isfinite(e) & ((e < pick.energy) | on_flat))
        adm = np.zeros(m, dtype=bool)
        adm[need] = _admissible_s(nu_s[need], q_s[need])
        pick.offer(np.where(adm, e, np.inf), _S, nu_s, q_s, 1.0)
        take = on_flat & adm & (e < s_e)
        s_e[take], s_nu[take], s_q[take] = e[take], nu_s[take], q_s[take]

    found = pick.code != _UNRESOLVED
    u = _unit(np.where(found, pick.nu, 0.0), np.where(found, pick.q, 0.0))
    sign_z = np.where(pick.code == _S, -1.0, 1.0)
    ell = pick.ell
    has_s = np.isfinite(s_nu)
    us = _unit(np.where(has_s, s_nu, 0.0), np.where(has_s, s_q, -2.0))

    def put(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        full = np.full(n, np.nan)
        full[ii] = np.where(mask, values, np.nan)
        return full

    fx, fz = u.fx / ell**2, sign_z * u.fz / ell**2
    sfx, sfz = us.fx, -us.fz
    out = {
        "energy": put(u.energy / ell, found), "fx": put(fx, found), "fz": put(fz, found),
        "force": put(np.hypot(fx, fz), found), "mu_min": put(_mu(pick.nu), found),
        "tip_angle_deg": put(np.degrees(sign_z * u.tip_angle), found),
        "lift_off": put(1.0 - ell, found), "nu": put(pick.nu, found), "q": put(pick.q, found),
        "s_energy": put(us.energy, has_s), "s_fx": put(sfx, has_s), "s_fz": put(sfz, has_s),
        "s_force": put(np.hypot(sfx, sfz), has_s), "s_mu_min": put(_mu(s_nu), has_s),
        "s_tip_angle_deg": put(-np.degrees(us.tip_angle), has_s), "s_nu": put(s_nu, has_s),
        "s_q": put(s_q, has_s),
    }
    code = np.full(n, _UNREACHABLE, dtype=np.int8)
    code[ii] = pick.code
    above = np.zeros(n, dtype=bool)
    above[ii] = found & (pick.code != _CT)

    # The flat state: zero energy, the Euler load along the strip, no friction cone wide enough.
    code[flat] = _FLAT
    above[flat] = True
    for name, value in (("energy", 0.0), ("fx", -EULER_LOAD), ("fz", 0.0), ("force", EULER_LOAD),
                        ("mu_min", np.inf), ("tip_angle_deg", 0.0), ("lift_off", 0.0),
                        ("s_energy", 0.0), ("s_fx", -EULER_LOAD), ("s_fz", 0.0),
                        ("s_force", EULER_LOAD), ("s_mu_min", np.inf), ("s_tip_angle_deg", 0.0)):
        out[name][flat] = value

    return ElasticaGrid(
        x=xf.reshape(shape).copy(), z=zf.reshape(shape).copy(), branch_code=code.reshape(shape),
        above_table=above.reshape(shape), **{k: v.reshape(shape) for k, v in out.items()},
    )


def is_reachable(x: float, z: float) -> bool:
    """Whether finger #2 can hold the tip at (x, z) (units of L): z ≥ 0 and x² + z² < 1, or (1, 0)."""
    return (x == 1.0 and z == 0.0) or (z >= 0.0 and x * x + z * z < 1.0)


def solve_point(x: float, z: float) -> ElasticaSolution:
    """Least-energy admissible shape ending at (x, z) in units of L (branch 'unreachable' outside)."""
    return solve_grid(np.array([float(x)]), np.array([float(z)])).at(0)


@dataclass(frozen=True)
class DimensionalScale:
    """Strip length (mm) and flexural rigidity R_f (N·mm²) that scale the unit solutions."""

    length_mm: float
    rigidity_n_mm2: float

    @classmethod
    def from_bending_stiffness(cls, length_mm: float, stiffness_n_mm: float, width_mm: float) -> DimensionalScale:
        """R_f = bending stiffness per unit width (N·mm, = N·mm²/mm) × strip width (mm)."""
        return cls(length_mm, stiffness_n_mm * width_mm)

    def energy_n_mm(self, energy: np.ndarray | float) -> np.ndarray | float:
        """U in N·mm (= mJ) from U in R_f / L."""
        return energy * self.rigidity_n_mm2 / self.length_mm

    def force_n(self, force: np.ndarray | float) -> np.ndarray | float:
        """Force in N from force in R_f / L²."""
        return force * self.rigidity_n_mm2 / self.length_mm**2

    def solve_grid_mm(self, x_mm: np.ndarray | float, z_mm: np.ndarray | float) -> ElasticaGrid:
        """`solve_grid` at positions in mm (finger #1 at the origin); results stay non-dimensional."""
        return solve_grid(np.asarray(x_mm, dtype=float) / self.length_mm, np.asarray(z_mm, dtype=float) / self.length_mm)
