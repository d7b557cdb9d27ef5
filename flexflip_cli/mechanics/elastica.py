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
so it is never returned. ``unresolved`` names a point where no candidate converged; none of the
201 × 101 map's points is.

Taut strips. Near the circle x² + z² = 1 the strip is pulled nearly straight: the curvature
gathers in a boundary layer of width ~1/√P at the clamp and 1 − m = 1 − k² falls far below
double precision (to 1e-500 and beyond). Two things keep these exact: `jacobi` evaluates the
Jacobi functions from the exact 1 − m (scipy's ellipj sees only m), and beyond 1 − m ~ 1e-17
the C shape is solved in the m → 1 limit (`_solve_taut`), where ν can be any size. Both agree
with a collocation solution (scipy's solve_bvp) to ~1e-13 in energy and force.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq
from scipy.spatial import cKDTree
from scipy.special import ellipe, ellipj, ellipkm1, elliprd, elliprf, expit

BRANCHES: tuple[str, ...] = ("unreachable", "flat", "s_curve", "c_on_table", "c_free", "unresolved")
_UNREACHABLE, _FLAT, _S, _CT, _CF, _UNRESOLVED = range(6)

# Clamped–pinned Euler load (tan β = β, β = 4.4934...): the force at the flat limit.
EULER_LOAD: float = float(brentq(lambda b: np.tan(b) - b, 4.4, 4.6)) ** 2

# ν = log tan(θ0/2) range sampled for starts: θ0 from ~1e-5 rad (nearly flat) to 1 − m ≈ 1e-26
# (K ≈ 31). Tauter strips are solved in the m → 1 limit (`_solve_taut`), where ν may be any size.
# Even steps up to _NU_MID, geometric beyond; q is also clustered about the middle of its range
# from _NU_CLUSTER on (see `_sample_family`).
_NU_MIN, _NU_MID, _NU_MAX = -10.0, 17.0, 30.0
_NU_CLUSTER = 0.0
_STARTS = 3
# Where no shape is found, the nearest samples are tried too, this many.
_RETRY_STARTS = 12
_NEIGHBOURS = 32
_START_RADIUS = 0.05
# S shapes beyond θ0 ≈ 176° are self-crossing loops; their samples would crowd the starts.
_NU_MAX_S = 4.0
# Finite-difference steps in ν and q: large enough to see 1 − X ∝ k² at the smallest k.
_H_NU, _H_Q = 1e-6, 1e-7
_TOL = 1e-13
# Below this 1 − m, scipy's ellipj (which takes m alone) gives way to `jacobi`'s exact-m1 forms.
_M1_SCIPY = 1e-6
# Below this 1 − m (and outside the first-order series' range) the functions are their m = 1
# limits (tanh, sech, gd): their absolute error, at most ~e^(−K), is below double precision.
_M1_LIMIT = 1e-30
_LN4 = float(np.log(4.0))
# Taut shapes from the m → 1 limit keep u0 at least this far from ±K (so K ≥ 20, 1 − m < 1e-16):
# the limit's error is O(e^(−2 × margin)), below double precision.
_TAUT_MARGIN = 20.0
# From this λ on, a root of the limit is a start for Newton on the exact forms (pulled strips next
# to the flat state, where the small-deflection start of `_near_flat_c` loses θ0).
_TAUT_START = 10.0
_ACCEPT = 1e-10
# Near-flat starts (`_near_flat`) for targets with 1 − X below _FLAT_EPS (Z ~ √(1 − X) there),
# scaled from shapes at ν = _NU_FLAT (θ0 ≈ 3e-5 rad), where the leading-order scaling holds to ~1e-9.
_FLAT_EPS, _NU_FLAT = 0.02, -11.0


@dataclass(frozen=True)
class _Unit:
    """Tip of a unit-length clamped shape (θ0, q) and its mechanics, all arrays."""

    x: np.ndarray
    z: np.ndarray
    energy: np.ndarray
    fx: np.ndarray
    fz: np.ndarray
    tip_angle: np.ndarray


def jacobi(u: np.ndarray, m: np.ndarray, m1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """sn, cn, dn and am(u | m), with the complementary parameter m1 = 1 − m given exactly.

    scipy.special.ellipj takes m alone, so for a taut strip (1 − m below ~1e-6) it sees a rounded
    1 − m, and below 1.1e-16 it sees m = 1; taut shapes go far beyond. Where 1 − m is small this
    uses the expansion to first order in m1 about m = 1 where it is exact to double precision,
    the m = 1 limit where m1 itself is negligible, and elsewhere the same descending-Landen (AGM)
    recurrence as ellipj started from √m1 (good to ~1e-12 near ±K, where Landen loses digits).
    dn = √(m1 + m cn²) keeps every value consistent with one amplitude φ. Checked against mpmath:
    am and cn within 4e-13 for 1 − m from 1e-6 to 1e-300.
    """
    u, m, m1 = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (u, m, m1)))
    shape = u.shape
    sn, cn, dn, ph = (np.array(v, dtype=float, ndmin=1) for v in ellipj(u.ravel(), m.ravel()))
    u, m, m1 = u.ravel(), m.ravel(), m1.ravel()
    with np.errstate(divide="ignore"):
        # First order in m1 about m = 1 (A&S 16.15) is exact to double precision while
        # m1 e^(2|u|) < 1e-8 (its error is O(m1² e^(4|u|))); below _M1_LIMIT the m = 1 limit is
        # good to e^(−K) everywhere. The AGM covers the rest, where it keeps ~1e-12.
        series = (m1 < _M1_SCIPY) & (np.log(m1) + 2.0 * np.abs(u) < np.log(1e-8))
    limit = (m1 < _M1_LIMIT) & ~series
    for mask, first_order in ((series, True), (limit, False)):
        if not mask.any():
            continue
        uu, ul = u[mask], np.abs(u[mask])
        th, sech = np.tanh(uu), 2.0 * np.exp(-ul) / (1.0 + np.exp(-2.0 * ul))
        gd = 2.0 * np.arctan(np.tanh(uu / 2.0))
        if first_order:
            # w = ¼ m1 (sinh u cosh u − u), with m1 sinh u cosh u = ±(m1 e^(2|u|) − m1 e^(−2|u|)) / 4
            # written so that neither overflows (m1 may have underflowed to 0).
            mk = m1[mask]
            with np.errstate(divide="ignore"):
                grow = np.exp(np.log(mk) + 2.0 * ul)
            w = 0.25 * (np.sign(uu) * (grow - mk * np.exp(-2.0 * ul)) / 4.0 - mk * uu)
            sn[mask], cn[mask], ph[mask] = th + w * sech * sech, sech - w * th * sech, gd + w * sech
        else:
            sn[mask], cn[mask], ph[mask] = th, sech, gd
    near = (m1 < _M1_SCIPY) & ~series & ~limit
    if np.any(near):
        un, mn, b = u[near], m[near], np.sqrt(m1[near])
        a, c = [np.ones_like(un)], [np.sqrt(mn)]
        # Quadratic once a ≈ b; ~log2(log(1/m1)) linear steps before. Rounding can leave
        # |c| / a at a few ulp, so the tolerance sits above it and the count is capped.
        while np.any(np.abs(c[-1]) > 4e-16 * a[-1]) and len(a) < 24:
            ai = a[-1]
            c.append((ai - b) / 2.0)
            a.append((ai + b) / 2.0)
            b = np.sqrt(ai * b)
        phi = 2.0 ** (len(a) - 1) * a[-1] * un
        for ai, ci in zip(a[:0:-1], c[:0:-1]):
            phi = (np.arcsin(ci * np.sin(phi) / ai) + phi) / 2.0
        sn[near], cn[near], ph[near] = np.sin(phi), np.cos(phi), phi
    dn = np.sqrt(m1 + m * cn * cn)
    return sn.reshape(shape), cn.reshape(shape), dn.reshape(shape), ph.reshape(shape)


def ellipeinc(phi: np.ndarray, m: np.ndarray, m1: np.ndarray | None = None) -> np.ndarray:
    """E(φ | m), the incomplete elliptic integral of the second kind, stable for m → 1.

    scipy.special.ellipeinc returns wrong values at isolated arguments (e.g. φ = 1.2463919815389,
    m = 0.8261147659850 gives 1.087 instead of 1.015), and the usual Carlson form
    sin φ R_F − (m/3) sin³φ R_D cancels two infinities as m → 1 and φ → π/2. This uses the form
    of DLMF 19.25.9 in which every term is positive,
    E = m1 sin φ R_F(cos²φ, Δ², 1) + (m m1 / 3) sin³φ R_D(cos²φ, 1, Δ²) + m sin φ cos φ / Δ,
    Δ² = m1 + m cos²φ, extended beyond |φ| ≤ π/2 by E(φ + jπ) = E(φ) + 2j E(m).
    """
    phi, m = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(m, dtype=float))
    m1 = 1.0 - m if m1 is None else np.broadcast_to(np.asarray(m1, dtype=float), phi.shape)
    j = np.round(phi / np.pi)
    r = phi - j * np.pi
    sn, cn = np.sin(r), np.cos(r)
    x, y = cn * cn, m1 + m * cn * cn
    with np.errstate(divide="ignore", invalid="ignore"):
        tail = np.where(y > 0.0, m * sn * cn / np.sqrt(y), 0.0)
        rest = np.where(m1 > 0.0, m1 * sn * elliprf(x, y, 1.0) + m * m1 * sn**3 * elliprd(x, 1.0, y) / 3.0, 0.0)
    local = rest + tail
    return local + 2.0 * j * ellipe(m)


def _modulus(nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """m = k² and 1 − m for ν = log tan(θ0 / 2); ν stretches both the flat and the taut limit."""
    return expit(2.0 * nu), expit(-2.0 * nu)


def _quarter_period(nu: np.ndarray, m1: np.ndarray) -> np.ndarray:
    """K(m) from the exact 1 − m; K = ln(4 / k') = ν + ln 4 once 1 − m is below `_M1_LIMIT`."""
    with np.errstate(over="ignore"):
        return np.where(m1 < _M1_LIMIT, np.asarray(nu, dtype=float) + _LN4, ellipkm1(m1))


def _theta0(nu: np.ndarray) -> np.ndarray:
    """θ0 (rad) from ν, = 2 arctan e^ν, written so that no exponential overflows."""
    nu = np.asarray(nu, dtype=float)
    return np.where(nu < 0.0, 2.0 * np.arctan(np.exp(np.minimum(nu, 0.0))), np.pi - 2.0 * np.arctan(np.exp(-np.maximum(nu, 0.0))))


def _unit(nu: np.ndarray, q: np.ndarray) -> _Unit:
    """Closed form of the unit shape clamped flat at the origin with its tip an inflection."""
    m, m1 = _modulus(nu)
    k = np.sqrt(m)
    big_k = _quarter_period(nu, m1)
    u0 = q * big_k
    lam = (1.0 - q) * big_k
    sn0, cn0, dn0, ph0 = jacobi(u0, m, m1)
    de = ellipe(m) - ellipeinc(ph0, m, m1)
    psi = -2.0 * np.arctan2(k * sn0, dn0)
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
    m, m1 = _modulus(np.asarray(nu, dtype=float))
    k = np.sqrt(m)
    big_k = _quarter_period(nu, m1)
    u0 = q * big_k
    lam = (1.0 - q) * big_k
    sn0, cn0, dn0, ph0 = jacobi(u0, m, m1)
    _, cn, _, ph = jacobi(u0 + lam * s, m, m1)
    along = (2.0 * (ellipeinc(ph, m, m1) - ellipeinc(ph0, m, m1)) - lam * s) / lam
    across = 2.0 * k * (cn0 - cn) / lam
    psi = -2.0 * np.arctan2(k * sn0, dn0)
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


@lru_cache(maxsize=None)
def _sample_family(q_lo: float, q_hi: float, nu_max: float = _NU_MAX) -> _Family:
    """Sample (ν, q) densely; split by the sign of the Jacobian of (ν, q) → (X, Z).

    An even mesh up to `_NU_MID`. A taut shape's clamp sits at u0 = qK = O(1) while K grows with
    ν, so from `_NU_CLUSTER` on q is also sampled geometrically towards the middle of its range,
    and ν geometrically beyond `_NU_MID`. The clusters stay out of gentle shapes (small ν), where
    they would crowd the near samples with one kind of start.
    """
    q_even = np.linspace(q_lo, q_hi, 202)[1:-1]
    nu_even = np.linspace(_NU_MIN, min(nu_max, _NU_MID), 241)
    meshes = [(nu_even, q_even)]
    if nu_max > _NU_MID:
        mid, half = (q_lo + q_hi) / 2.0, (q_hi - q_lo) / 2.0
        near = np.geomspace(1e-4, 0.3, 60) * half
        q_all = np.unique(np.concatenate([q_even, mid - near, mid + near]))
        nu_taut = np.concatenate([nu_even[nu_even >= _NU_CLUSTER], np.geomspace(_NU_MID, nu_max, 41)[1:]])
        meshes = [(nu_even[nu_even < _NU_CLUSTER], q_even), (nu_taut, q_all)]
    nus, qs, xs, zs, es, dets = [], [], [], [], [], []
    for nu, q in meshes:
        nn, qq = np.meshgrid(nu, q, indexing="ij")
        u = _unit(nn, qq)
        dx_n, dx_q = np.gradient(u.x, nu, q)
        dz_n, dz_q = np.gradient(u.z, nu, q)
        for acc, v in zip((nus, qs, xs, zs, es, dets), (nn, qq, u.x, u.z, u.energy, dx_n * dz_q - dx_q * dz_n)):
            acc.append(v.ravel())
    det = np.concatenate(dets)
    pts = np.column_stack([np.concatenate(xs), np.concatenate(zs)])
    trees = []
    for sign in (1.0, -1.0):
        idx = np.flatnonzero(np.sign(det) == sign)
        trees.append((cKDTree(pts[idx]), idx))
    return _Family(q_lo, q_hi, np.concatenate(nus), np.concatenate(qs), np.concatenate(es), tuple(trees))


def _jacobian_det(nu: np.ndarray, q: np.ndarray, u: _Unit) -> np.ndarray:
    """det ∂(X, Z)/∂(ν, q) by forward differences (its sign names the sheet)."""
    un, uq = _unit(nu + _H_NU, q), _unit(nu, q + _H_Q)
    return ((un.x - u.x) * (uq.z - u.z) - (uq.x - u.x) * (un.z - u.z)) / (_H_NU * _H_Q)


def _newton(
    fam: _Family, nu: np.ndarray, q: np.ndarray, xt: np.ndarray, zt: np.ndarray, patience: int = 6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised Newton on (ν, q) for tip(ν, q) = (xt, zt); returns ν, q, converged.

    An iterate still 1e-6 or more off after `patience` steps is given up (most targets have no
    solution on a given sheet, and a converging one is well inside 1e-6 by then).
    """
    nu, q = nu.copy(), q.copy()
    q_lo, q_hi = fam.q_lo + 1e-12, fam.q_hi - 1e-12
    active = np.arange(nu.size)
    for it in range(25):
        n_a, q_a = nu[active], q[active]
        u = _unit(n_a, q_a)
        rx, rz = u.x - xt[active], u.z - zt[active]
        res = np.hypot(rx, rz)
        # Converged, or (after a dozen steps) not converging from this start: stop iterating it.
        keep = (res >= _TOL) & ((it < patience) | (res < 1e-6))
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


def _solve_family(fam: _Family, xt: np.ndarray, zt: np.ndarray, nearest: bool = False,
                  starts: int = _STARTS) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Newton from nearby samples of each orientation sheet, lowest energy first; (ν, q, ok) per sheet.

    Samples are uneven in (X, Z) (self-crossing loops of large θ0 pass everywhere), so the
    nearest sample is a poor start; the least-energy samples among the near ones lead to the
    least-energy equilibrium of the sheet, which is the one that matters. Near a fold of the
    sheet the least-energy samples can all lead off it; `nearest` then orders by distance.
    """
    pts = np.column_stack([xt, zt])
    out = []
    for tree, idx in fam.trees:
        dist, j = tree.query(pts, k=_NEIGHBOURS, distance_upper_bound=_START_RADIUS)
        j = np.minimum(j, idx.size - 1)
        e = np.where(np.isfinite(dist), fam.energy[idx[j]], np.inf)
        order = np.argsort(dist if nearest else e, axis=1)
        j = np.take_along_axis(j, order, axis=1)
        nu, q = np.full(xt.size, np.nan), np.full(xt.size, np.nan)
        ok = np.zeros(xt.size, dtype=bool)
        for attempt in range(starts):
            # No sample near the target (a taut state, left to `_solve_taut`): skip.
            todo = np.flatnonzero(~ok & np.isfinite(e[np.arange(xt.size), order[:, attempt]]))
            if todo.size == 0:
                break
            start = idx[j[todo, attempt]]
            nu[todo], q[todo], ok[todo] = _newton(fam, fam.nu[start], fam.q[start], xt[todo], zt[todo],
                                                  16 if nearest else 6)
        out.append((nu, q, ok))
    return out


@lru_cache(maxsize=None)
def _flat_table(q_lo: float, q_hi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, 1 − X and Z / √(1 − X) of the family's shapes at `_NU_FLAT` (nearly flat)."""
    q = np.linspace(q_lo, q_hi, 4001)[1:-1]
    u = _unit(np.full_like(q, _NU_FLAT), q)
    eps = 1.0 - u.x
    keep = eps > 0.0
    return q[keep], eps[keep], u.z[keep] / np.sqrt(eps[keep])


def _near_flat(fam: _Family, xt: np.ndarray, zt: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Newton from the small-deflection scaling near (1, 0); (ν, q, ok) per root, up to 3.

    As θ0 → 0 a family's tip is 1 − X = c(q) e^(2ν), Z = r(q) √(1 − X) to leading order, so a
    target fixes q by r(q) = Z / √(1 − X) (one root per branch through the flat point) and then
    ν. The sampled starts miss these shapes: their (X, Z) crowd into a sliver near (1, 0) where
    the nearest samples in energy or distance lie on other rays of r and Newton leaves them.
    """
    n = xt.size
    out = [(np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=bool)) for _ in range(3)]
    eps_t = 1.0 - xt
    near = np.flatnonzero((eps_t > 0.0) & (eps_t < _FLAT_EPS))
    if near.size == 0:
        return out
    q, eps, r = _flat_table(fam.q_lo, fam.q_hi)
    rt = zt[near] / np.sqrt(eps_t[near])
    d = r[None, :] - rt[:, None]
    cross = np.sign(d[:, :-1]) != np.sign(d[:, 1:])
    for nu_f, q_f, ok_f in out:
        has = cross.any(axis=1)
        if not has.any():
            break
        rows = np.flatnonzero(has)
        first = np.argmax(cross[rows], axis=1)
        cross[rows, first] = False
        w = d[rows, first] / (d[rows, first] - d[rows, first + 1])
        q0 = q[first] + w * (q[first + 1] - q[first])
        e0 = eps[first] + w * (eps[first + 1] - eps[first])
        sel = near[rows]
        nu0 = _NU_FLAT + 0.5 * np.log(eps_t[sel] / e0)
        nu_n, q_n, ok_n = _newton(fam, nu0, q0, xt[sel], zt[sel], 16)
        nu_f[sel], q_f[sel], ok_f[sel] = nu_n, q_n, ok_n
    return out


@lru_cache(maxsize=None)
def _linear_c_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Small-deflection C shapes clamped flat and moment-free at the tip: the signed load
    parameter p, Z / √(1 − X) and the amplitude A per √(1 − X).

    Linearised about the flat strip, w'''' + P w'' = 0 with w(0) = w'(0) = w''(1) = 0, so
    w' = A k (cos k(1 − s) − cos k) under compression P = k² (p = k ∈ (0, π), the C family up to
    the half-wave at π) and w' = A k (cosh k − cosh k(1 − s)) / cosh k under tension P = −k²
    (p = −k); 1 − X = ½ ∫ w'² fixes A. Tension spans Z / √(1 − X) from √15 / 3 (no load) to √2
    (the rim): the strip is pulled and the compression start of `_near_flat` has no root there.
    Written without cancellation at small k (products of sines, 48-point Gauss–Legendre), in
    closed form beyond k = 1/2.
    """
    from scipy.special import roots_legendre

    p = np.concatenate([-np.geomspace(300.0, 1e-6, 1200), np.linspace(1e-6, np.pi - 1e-9, 600)])
    k = np.abs(p)
    t, wq = roots_legendre(48)
    t, wq = (t + 1.0) / 2.0, wq / 2.0
    kk, comp = k[:, None], p[:, None] > 0.0
    with np.errstate(over="ignore"):
        # w' / A at s = 1 − t.
        dw = np.where(comp, 2.0 * kk * np.sin(kk * (1.0 + t) / 2.0) * np.sin(kk * (1.0 - t) / 2.0),
                      2.0 * kk * np.sinh(kk * (1.0 + t) / 2.0) * np.sinh(kk * (1.0 - t) / 2.0) / np.cosh(kk))
        sech = 1.0 / np.cosh(k)
    c, si, th = np.cos(k), np.sin(k), np.tanh(k)
    tip = np.where(p > 0.0, si - k * c, k - th)
    integral = np.where(p > 0.0, k * k * (0.5 + si * c / (2.0 * k) - 2.0 * c * si / k + c * c),
                        k * k * (1.0 - 1.5 * th / k + 0.5 * sech * sech))
    small = k < 0.5
    tip = np.where(small, np.sum(wq * dw, axis=1), tip)
    integral = np.where(small, np.sum(wq * dw * dw, axis=1), integral)
    amp = np.sqrt(2.0 / integral)
    return p, tip * amp, amp


def _force_to_unit(fx: np.ndarray, fz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ν, q) of the C near (1, 0) whose tip force is about (fx, fz) (see `_linear_c_table`).

    θ0 = φ(1) − ψ, the tip slope less the force line's angle ψ = atan2(−fz, −fx); to first order
    the slope is fz h(P), h = (1 − cos k) / (k² cos k) under compression P = −fx = k² and
    (1 − sech k) / k² under tension (both ½ at P = 0). Under tension θ0 is π − δ with
    δ = (atan y − y) + y sech k, y = fz / fx, computed as that small difference (which rounding
    would lose; ν ~ −log δ). √|F| = (1 − q) K. The force is smooth where the load passes zero,
    unlike (ν, q) (ν turns from −∞ to +∞ there); the shapes themselves are exact closed forms.
    """
    k = np.sqrt(np.abs(fx))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        sech = 1.0 / np.cosh(k)
        h = np.where(fx <= 0.0, 2.0 * np.sin(k / 2.0) ** 2 / (k * k * np.cos(k)),
                     2.0 * np.sinh(k / 2.0) ** 2 * sech / (k * k))
        h = np.where(k < 1e-4, 0.5 + 5.0 * fx / 24.0, h)
        theta0 = fz * h + np.arctan2(fz, -fx)
        y = fz / np.where(fx > 0.0, fx, 1.0)
        y2 = y * y
        atan_less_y = np.where(np.abs(y) < 0.1, -y * y2 * (1 / 3 - y2 * (1 / 5 - y2 * (1 / 7 - y2 / 9))), np.arctan(y) - y)
        delta = atan_less_y + y * sech
        nu = np.where(fx <= 0.0, np.log(np.tan(theta0 / 2.0)), -np.log(np.tan(delta / 2.0)))
    q = 1.0 - np.sqrt(np.hypot(fx, fz)) / _quarter_period(np.nan_to_num(nu), _modulus(np.nan_to_num(nu))[1])
    return nu, np.where(np.isfinite(nu), q, np.nan)


def _near_flat_c(xt: np.ndarray, zt: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The free C near (1, 0) from its small-deflection shape; (ν, q, ok).

    Z / √(1 − X) fixes the load (it falls monotonically from √2 under strong tension to 2 / √3 at
    the half-wave) and 1 − X the amplitude; from there a damped Newton in the tip force (fx,
    fz / √(1 − X)), where the map to the tip is well conditioned, with central differences and
    backtracking.
    """
    n = xt.size
    nu_f, q_f, ok_f = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=bool)
    eps_t = 1.0 - xt
    near = np.flatnonzero((eps_t > 0.0) & (eps_t < _FLAT_EPS))
    p_tab, r_tab, amp_tab = _linear_c_table()
    rt = zt[near] / np.sqrt(eps_t[near])
    inside = (rt < r_tab[0]) & (rt > r_tab[-1])
    near, rt = near[inside], rt[inside]
    if near.size == 0:
        return [(nu_f, q_f, ok_f)]
    x, z, root = xt[near], zt[near], np.sqrt(eps_t[near])
    # r falls as p rises: interpolate on the reversed arrays.
    p = np.interp(rt, r_tab[::-1], p_tab[::-1])
    k = np.abs(p)
    fx = -p * k
    g = np.interp(rt, r_tab[::-1], amp_tab[::-1]) * k**3 * np.where(p > 0.0, np.cos(k), 1.0)

    def residual(fx: np.ndarray, g: np.ndarray, i: np.ndarray) -> np.ndarray:
        u = _unit(*_force_to_unit(fx, g * root[i]))
        return np.stack([(u.x - x[i]) / root[i] ** 2, (u.z - z[i]) / root[i]])

    active = np.arange(near.size)
    res = residual(fx, g, active)
    for _ in range(40):
        norm = np.hypot(*res[:, active])
        active = active[np.isfinite(norm) & (norm * root[active] > 0.1 * _ACCEPT)]
        if active.size == 0:
            break
        fa, ga, ra = fx[active], g[active], res[:, active]
        hf, hg = 1e-6 * np.maximum(1.0, np.abs(fa)), 1e-6 * np.maximum(1.0, np.abs(ga))
        jf = (residual(fa + hf, ga, active) - residual(fa - hf, ga, active)) / (2.0 * hf)
        jg = (residual(fa, ga + hg, active) - residual(fa, ga - hg, active)) / (2.0 * hg)
        det = jf[0] * jg[1] - jg[0] * jf[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            df = np.nan_to_num(-(jg[1] * ra[0] - jg[0] * ra[1]) / det)
            dg = np.nan_to_num(-(-jf[1] * ra[0] + jf[0] * ra[1]) / det)
        # Halve the step until the residual falls (at most 30 times), then drop the iterates
        # that no step improves.
        step, better = np.ones(active.size), np.zeros(active.size, dtype=bool)
        for _ in range(30):
            todo = np.flatnonzero(~better)
            if todo.size == 0:
                break
            fn, gn = fa[todo] + step[todo] * df[todo], ga[todo] + step[todo] * dg[todo]
            rn = residual(fn, gn, active[todo])
            fell = np.hypot(*rn) < np.hypot(*ra[:, todo])
            done = active[todo[fell]]
            fx[done], g[done], res[:, done] = fn[fell], gn[fell], rn[:, fell]
            better[todo[fell]] = True
            step[todo] /= 2.0
        active = active[better]
    nu, q = _force_to_unit(fx, g * root)
    good = np.isfinite(nu) & (q > -1.0) & (q < 1.0)
    u = _unit(np.where(good, nu, 0.0), np.where(good, q, 0.0))
    ok = good & (np.hypot(u.x - x, u.z - z) < _ACCEPT)
    nu_f[near], q_f[near], ok_f[near] = nu, q, ok
    return [(nu_f, q_f, ok_f)]


def _solve_taut(xt: np.ndarray, zt: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """C shapes pulled taut (u0 ≥ `_TAUT_MARGIN` from ±K), in the m → 1 limit; (ν, q, ok) per root, up to 3.

    There sn = tanh, cn = dn = sech, and with t = gd(u0) the tip is (X, Z) = −(cos ψ, sin ψ) +
    R(ψ)(2 de, 2 cos t) / λ, ψ = −2t, de = 1 − sin t. Rotating back, v = R(2t)(X, Z) + (1, 0)
    must point at π/4 + t/2 (its components are in the ratio de : cos t), a scalar equation in t
    solved by bisection on a bracketing scan; then λ = 2 cos t / v_z, K = λ + u0 and ν = K − ln 4.
    """
    # t = gd(u0): an even scan, and one even in u0 out to |u0| = 16, where a strip pulled nearly
    # straight from near the flat state has its clamp (t within 1e-3 of ±π/2; the even scan's
    # last point is 0.013 from it).
    tail = 2.0 * np.arctan(np.tanh(np.linspace(2.5, 16.0, 541) / 2.0))
    ts = np.unique(np.concatenate([-tail, np.linspace(-np.pi / 2, np.pi / 2, 241)[1:-1], tail]))
    # |tip − unit circle| ≤ 2 √(2 − 2 sin t) / λ ≤ 4 / λ: with λ ≥ 20 only r ≥ 0.8 can be taut.
    near = np.flatnonzero(np.hypot(xt, zt) >= 1.0 - 4.0 / _TAUT_MARGIN - 1e-9)
    full = [(np.full(xt.size, np.nan), np.full(xt.size, np.nan), np.zeros(xt.size, dtype=bool)) for _ in range(3)]
    for (nu, q, ok), (nu_f, q_f, ok_f) in zip(_taut_roots(xt[near], zt[near], ts), full):
        nu_f[near], q_f[near], ok_f[near] = nu, q, ok
    return full


def _taut_roots(xt: np.ndarray, zt: np.ndarray, ts: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The roots of `_solve_taut` at the targets given, from a scan over ts."""
    n = xt.size

    def v(t: np.ndarray, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(2.0 * t), np.sin(2.0 * t)
        return c * x - s * z + 1.0, s * x + c * z

    def mismatch(t: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """v × (cos β, sin β), β = π/4 + t/2: zero where v points along β or against it."""
        vx, vz = v(t, x, z)
        beta = np.pi / 4 + t / 2
        return vx * np.sin(beta) - vz * np.cos(beta)

    d = mismatch(ts[None, :], xt[:, None], zt[:, None])
    vx, vz = v(ts[None, :-1], xt[:, None], zt[:, None])
    # λ ≥ 20 needs |v| = 2 √(de² + cos² t) / λ ≤ 0.2, and v must point along β, not against it.
    cross = (np.sign(d[:, :-1]) != np.sign(d[:, 1:])) & (vx > 0.0) & (vz > 0.0) & (np.hypot(vx, vz) < 0.3)
    out = []
    for _ in range(3):
        has = cross.any(axis=1)
        if not has.any():
            break
        first = np.argmax(cross, axis=1)
        cross[np.arange(n), first] = False
        lo, hi = ts[first], ts[first + 1]
        d_lo = mismatch(lo, xt, zt)
        # A bracket of π/240 halved 44 times is below 1e-15 rad.
        for _ in range(44):
            mid = (lo + hi) / 2.0
            d_mid = mismatch(mid, xt, zt)
            left = np.sign(d_mid) == np.sign(d_lo)
            lo, d_lo = np.where(left, mid, lo), np.where(left, d_mid, d_lo)
            hi = np.where(left, hi, mid)
        t = (lo + hi) / 2.0
        _, vz_t = v(t, xt, zt)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = 2.0 * np.cos(t) / vz_t
        u0 = np.arcsinh(np.tan(t))
        big_k = lam + u0
        ok = has & (lam >= _TAUT_MARGIN) & (u0 + big_k >= _TAUT_MARGIN)
        # Less taut (λ from _TAUT_START on) the limit is only a start: Newton on the exact forms.
        polish = has & ~ok & (lam >= _TAUT_START) & (u0 + big_k >= _TAUT_START)
        usable = ok | polish
        nu = np.where(usable, big_k - _LN4, np.nan)
        q = np.where(usable, u0 / np.where(usable, big_k, 1.0), np.nan)
        if ok.any():
            u = _unit(np.where(ok, nu, 0.0), np.where(ok, q, 0.0))
            ok &= np.hypot(u.x - xt, u.z - zt) < _ACCEPT
        idx = np.flatnonzero(polish)
        if idx.size:
            nu_p, q_p, ok_p = _newton(_sample_family(-1.0, 1.0), nu[idx], q[idx], xt[idx], zt[idx], 16)
            nu[idx], q[idx], ok[idx] = nu_p, q_p, ok_p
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
        m, m1 = float(expit(2.0 * nu)), float(expit(-2.0 * nu))
        return 2.0 * ellipe(m) / ellipkm1(m1) - 1.0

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
    psi = _unit(nu, q).tip_angle - theta0
    # Upward S: φ rises from 0 to θ0 − ψ, then falls to −(θ0 + ψ); within ±π z has its
    # minimum at an end, so only larger swings need the sampled check.
    ok = (theta0 - psi <= np.pi) & (theta0 + psi <= np.pi)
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
    """|tangential| / |normal| of the tip force, |cot θ0| = |sinh ν|: the force line makes θ0 with
    the tangent. A taut strip is pulled nearly along itself, so μ_min grows like e^ν / 2 (∞
    beyond ν ≈ 710, where no finite friction coefficient is representable)."""
    with np.errstate(over="ignore"):
        return np.abs(np.sinh(nu))


@dataclass(frozen=True)
class _Pick:
    """The running least-energy candidate per target."""

    energy: np.ndarray
    code: np.ndarray
    nu: np.ndarray
    q: np.ndarray
    ell: np.ndarray

    def offer(self, energy: np.ndarray, code: int, nu: np.ndarray, q: np.ndarray | float,
              ell: np.ndarray | float, at: np.ndarray | None = None) -> None:
        """Keep each candidate that beats the running one; `at` maps candidates to targets."""
        at = np.arange(self.energy.size) if at is None else at
        better = energy < self.energy[at]
        where = at[better]
        self.energy[where] = energy[better]
        self.code[where] = code
        self.nu[where] = nu[better]
        self.q[where] = np.broadcast_to(q, nu.shape)[better]
        self.ell[where] = np.broadcast_to(ell, nu.shape)[better]


def _energy(nu: np.ndarray, q: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Energy of the converged candidates, ∞ elsewhere."""
    return np.where(ok, _unit(np.where(ok, nu, 0.0), np.where(ok, q, 0.0)).energy, np.inf)


def _search_families(pick: _Pick, s_flat: _Pick, xt: np.ndarray, zt: np.ndarray, at: np.ndarray,
                     nearest: bool, starts: int) -> None:
    """Offer the free C and the upward S at targets `at`; keep the S followed from flat in s_flat."""
    x, z = xt[at], zt[at]
    fam_c = _sample_family(-1.0, 1.0)
    near_flat = _near_flat(fam_c, x, z) + _near_flat_c(x, z)
    for nu_c, q_c, ok_c in _solve_family(fam_c, x, z, nearest, starts) + near_flat:
        pick.offer(_energy(nu_c, q_c, ok_c), _CF, nu_c, q_c, 1.0, at)

    # Upward S: the downward-starting S family at the mirrored target. The sheet that holds the
    # flat state is the orientation of that family near k → 0 between the fold and Z = 0.
    probe_nu, probe_q = np.array([-7.0]), np.array([-2.3])
    flat_sign = np.sign(_jacobian_det(probe_nu, probe_q, _unit(probe_nu, probe_q)))[0]
    fam_s = _sample_family(-3.0, -1.0, _NU_MAX_S)
    for nu_s, q_s, ok_s in _solve_family(fam_s, x, -z, nearest, starts) + _near_flat(fam_s, x, -z):
        u = _unit(np.where(ok_s, nu_s, 0.0), np.where(ok_s, q_s, -2.0))
        e = np.where(ok_s, u.energy, np.inf)
        # Only candidates that could win or that lie on the branch from flat need the z ≥ 0 check.
        on_flat = ok_s & (np.sign(_jacobian_det(nu_s, q_s, u)) == flat_sign)
        need = np.flatnonzero(np.isfinite(e) & ((e < pick.energy[at]) | on_flat))
        adm = np.zeros(at.size, dtype=bool)
        adm[need] = _admissible_s(nu_s[need], q_s[need])
        pick.offer(np.where(adm, e, np.inf), _S, nu_s, q_s, 1.0, at)
        s_flat.offer(np.where(on_flat & adm, e, np.inf), _S, nu_s, q_s, 1.0, at)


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
    for nu_c, q_c, ok_c in _solve_taut(xt, zt):
        pick.offer(_energy(nu_c, q_c, ok_c), _CF, nu_c, q_c, 1.0)
    s_flat = _Pick(np.full(m, np.inf), np.full(m, _S, dtype=np.int8), np.full(m, np.nan), np.full(m, np.nan), np.ones(m))
    _search_families(pick, s_flat, xt, zt, np.arange(m), nearest=False, starts=_STARTS)
    again = np.flatnonzero(pick.code == _UNRESOLVED)
    if again.size:
        _search_families(pick, s_flat, xt, zt, again, nearest=True, starts=_RETRY_STARTS)
    s_nu, s_q = s_flat.nu, s_flat.q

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
    # Newton leaves the tip up to ~1e-13 off the target; near flat U ∝ 1 − X, so that is a large
    # relative error in U. U is corrected to the target to first order along ∇U = (fx, fz).
    tip_x, tip_z = 1.0 - ell + ell * u.x, sign_z * ell * u.z
    energy = u.energy / ell + fx * (xt - tip_x) + fz * (zt - tip_z)
    s_energy = us.energy + sfx * (xt - us.x) + sfz * (zt + us.z)
    out = {
        "energy": put(energy, found), "fx": put(fx, found), "fz": put(fz, found),
        "force": put(np.hypot(fx, fz), found), "mu_min": put(_mu(pick.nu), found),
        "tip_angle_deg": put(np.degrees(sign_z * u.tip_angle), found),
        "lift_off": put(1.0 - ell, found), "nu": put(pick.nu, found), "q": put(pick.q, found),
        "s_energy": put(s_energy, has_s), "s_fx": put(sfx, has_s), "s_fz": put(sfz, has_s),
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
