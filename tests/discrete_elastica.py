"""An independent reference for the least-energy strip: a chain of N rigid segments, minimised.

The strip of unit length and rigidity is N segments of length h = 1/N at angles φ_1..φ_N; the
clamp is a ghost segment at angle 0 half a segment before the first (so the scheme is second
order in h), the tip has no hinge (zero moment). Energy ½ Σ w_i (φ_i − φ_{i−1})², the tip pinned
at (X, Z) by two equalities, every node on or above the table (z_j ≥ 0).

Search: SLSQP from many generic starts on a coarse chain finds the local minima (each labelled
by its branch). Refinement: each distinct local minimum is carried to N and 2N segments by
Newton on the equality-constrained optimality conditions (exact Hessian), with the segments that
lay on the table held flat (the lift-off node scanned for the least energy), and checked to be a
constrained minimum (reduced Hessian positive definite) that stays on or above the table. The
discretisation error is |E_2N − E_N| (the extrapolated energy is (4 E_2N − E_N) / 3).
Nothing here uses flexflip's solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_banded
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits


@dataclass(frozen=True)
class LocalMinimum:
    """One discrete local minimum carried to N and 2N segments."""

    branch: str
    energy_n: float
    energy_2n: float

    @property
    def energy(self) -> float:
        """Richardson-extrapolated energy (R_f / L)."""
        return (4.0 * self.energy_2n - self.energy_n) / 3.0

    @property
    def error(self) -> float:
        """Discretisation error estimate of `energy`."""
        return abs(self.energy_2n - self.energy_n)


def _weights(n: int) -> np.ndarray:
    """Hinge stiffness 1/h, the clamp hinge 2/h (the ghost segment sits h/2 before the first)."""
    w = np.full(n, float(n))
    w[0] = 2.0 * n
    return w


def chain_energy(phi: np.ndarray) -> tuple[float, np.ndarray]:
    """Energy of the chain and its gradient in the segment angles."""
    w = _weights(phi.size)
    d = np.diff(np.concatenate([[0.0], phi]))
    g = w * d
    g[:-1] -= w[1:] * d[1:]
    return 0.5 * float(np.sum(w * d * d)), g


def node_heights(phi: np.ndarray) -> np.ndarray:
    """z of the nodes after each segment."""
    return np.cumsum(np.sin(phi)) / phi.size


def classify(phi: np.ndarray, flat_segments: int | None = None) -> str:
    """`c_on_table` if segments from the clamp lie flat on the table, `s_curve` if the curvature
    changes sign inside, `c_free` otherwise."""
    z = node_heights(phi)
    on = flat_segments if flat_segments is not None else int(np.argmax(z > 1e-7))
    if on >= 2:
        return "c_on_table"
    kappa = np.diff(np.concatenate([[0.0], phi]))
    big = np.max(np.abs(kappa))
    if np.max(kappa) > 0.05 * big and np.min(kappa) < -0.05 * big:
        return "s_curve"
    return "c_free"


def _slsqp(phi0: np.ndarray, x: float, z: float) -> tuple[np.ndarray, float, bool]:
    n = phi0.size
    h = 1.0 / n
    tri = np.tril(np.ones((n - 1, n)))
    cons = [{"type": "eq", "fun": lambda p: np.array([h * np.sum(np.cos(p)) - x, h * np.sum(np.sin(p)) - z]),
             "jac": lambda p: np.vstack([-h * np.sin(p), h * np.cos(p)])},
            {"type": "ineq", "fun": lambda p: h * np.cumsum(np.sin(p))[:-1],
             "jac": lambda p: tri * (h * np.cos(p))[None, :]}]
    res = minimize(chain_energy, phi0, jac=True, method="SLSQP", constraints=cons,
                   options={"maxiter": 400, "ftol": 1e-12})
    c = cons[0]["fun"](res.x)
    ok = np.max(np.abs(c)) < 1e-8 and np.min(cons[1]["fun"](res.x)) > -1e-8
    return res.x, float(res.fun), bool(ok)


def _newton(phi0: np.ndarray, x: float, z: float, fixed: int) -> tuple[np.ndarray, float] | None:
    """Constrained minimum near phi0 with φ_1..φ_fixed = 0; None if Newton fails or it is no minimum.

    The Hessian of the Lagrangian is tridiagonal, so each step solves it banded and eliminates the
    two multipliers by their 2 × 2 Schur complement.
    """
    n = phi0.size
    h = 1.0 / n
    w = _weights(n)
    phi = phi0.copy()
    phi[:fixed] = 0.0
    free = np.arange(fixed, n)
    main = (w + np.concatenate([w[1:], [0.0]]))[free]
    off = -w[1:][free[:-1]]

    def parts(p: np.ndarray, lm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        _, g = chain_energy(p)
        jac = np.vstack([-h * np.sin(p[free]), h * np.cos(p[free])])
        c = np.array([h * np.sum(np.cos(p)) - x, h * np.sum(np.sin(p)) - z])
        band = np.zeros((3, free.size))
        band[0, 1:], band[2, :-1] = off, off
        band[1] = main - h * lm[0] * np.cos(p[free]) - h * lm[1] * np.sin(p[free])
        return g[free] + jac.T @ lm, c, jac, band

    r, c, jac, band = parts(phi, np.zeros(2))
    lam = -np.linalg.lstsq(jac.T, r, rcond=None)[0]
    for _ in range(60):
        r, c, jac, band = parts(phi, lam)
        norm = np.linalg.norm(np.concatenate([r, c]))
        if norm < 1e-11:
            break
        try:
            sol = solve_banded((1, 1), band, np.column_stack([-r, jac.T]))
            y, a_mat = sol[:, 0], sol[:, 1:]
            dl = np.linalg.solve(jac @ a_mat, jac @ y + c)
        except (np.linalg.LinAlgError, ValueError):
            return None
        dx = y - a_mat @ dl
        t = 1.0
        while True:
            trial_phi, trial_lam = phi.copy(), lam + t * dl
            trial_phi[free] += t * dx
            tr, tc, _, _ = parts(trial_phi, trial_lam)
            if np.linalg.norm(np.concatenate([tr, tc])) < norm or t < 1e-4:
                break
            t /= 2.0
        phi, lam = trial_phi, trial_lam
    else:
        return None
    # A constrained minimum: the Hessian positive definite on the constraints' null space, i.e.
    # the KKT matrix has inertia (n, 2, 0); by Haynsworth's formula that is neg(H) + pos(S) = 2
    # with S = J H⁻¹ Jᵀ, and neg(H) of a tridiagonal H is the count of negative LDLᵀ pivots.
    pivots = np.empty(free.size)
    pivots[0] = band[1, 0]
    for i in range(1, free.size):
        pivots[i] = band[1, i] - off[i - 1] ** 2 / pivots[i - 1]
    try:
        schur = jac @ solve_banded((1, 1), band, jac.T)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if int(np.sum(pivots < 0.0)) + int(np.sum(np.linalg.eigvalsh(0.5 * (schur + schur.T)) > 0.0)) != 2:
        return None
    if np.min(node_heights(phi)[fixed:]) < -1e-12:
        return None
    return phi, chain_energy(phi)[0]


def _refine(phi_c: np.ndarray, x: float, z: float, n: int) -> tuple[float, np.ndarray, int] | None:
    """The coarse minimum phi_c carried to n segments; the lift-off node scanned if it lay on the table."""
    r = n // phi_c.size
    phi0 = np.repeat(phi_c, r)
    on = int(np.argmax(node_heights(phi_c) > 1e-7))
    if classify(phi_c) != "c_on_table":
        got = _newton(phi0, x, z, 0)
        return None if got is None else (got[1], got[0], 0)
    # Energy against the lift-off node is smooth with one minimum near the coarse one: walk downhill.
    cache: dict[int, tuple[np.ndarray, float] | None] = {}

    def at(a: int) -> float:
        if a not in cache:
            cache[a] = _newton(phi0, x, z, a) if 1 <= a <= n - 2 else None
        got = cache[a]
        return np.inf if got is None else got[1]

    a = on * r
    while True:
        here, down, up = at(a), at(a - 1), at(a + 1)
        if not np.isfinite(here) and not (np.isfinite(down) or np.isfinite(up)):
            return None
        if down < here and down <= up:
            a -= 1
        elif up < here:
            a += 1
        else:
            break
    got = cache[a]
    return None if got is None else (got[1], got[0], a)


def _starts(x: float, z: float, n: int, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Generic shapes: straight, arcs either way, S curves either way, on the table then lifting, random."""
    s = (np.arange(n) + 0.5) / n
    chord = np.arctan2(z, x)
    out = [np.full(n, chord), 2 * chord * s, 2 * chord * (1 - s)]
    for amp in (0.7, 2.0):
        out += [amp * np.sin(2 * np.pi * s) + chord * s, -amp * np.sin(2 * np.pi * s) + chord * s,
                amp * np.sin(np.pi * s) + chord * s]
    for a in (0.2, 0.5):
        out.append(np.where(s < a, 0.0, 2.5 * np.sin(np.pi * (s - a) / (1 - a))))
    k = np.arange(1, 6)
    while len(out) < count:
        out.append(chord + np.sin(np.pi * np.outer(s, k)) @ (rng.normal(0.0, 1.5, k.size) / k))
    return out[:count]


def local_minima(x: float, z: float, n: int = 200, coarse: int = 40, starts: int = 16,
                 seed: int = 0) -> list[LocalMinimum]:
    """Distinct discrete local minima ending at (x, z), least energy first (n and 2n segments)."""
    # Small dense solves: BLAS threads only contend (30× slower on a loaded two-core machine).
    with threadpool_limits(limits=1):
        return _local_minima(x, z, n, coarse, starts, seed)


def _local_minima(x: float, z: float, n: int, coarse: int, starts: int, seed: int) -> list[LocalMinimum]:
    rng = np.random.default_rng(seed)
    seen: list[tuple[float, str, np.ndarray]] = []
    for phi0 in _starts(x, z, coarse, starts, rng):
        phi, e, ok = _slsqp(phi0, x, z)
        if ok and not any(b == classify(phi) and abs(e - e2) < 1e-6 * max(1.0, e) for e2, b, _ in seen):
            seen.append((e, classify(phi), phi))
    out = []
    for _, _, phi in sorted(seen, key=lambda t: t[0]):
        one = _refine(phi, x, z, n)
        two = _refine(phi, x, z, 2 * n)
        if one is not None and two is not None:
            out.append(LocalMinimum(classify(two[1], two[2]), one[0], two[0]))
    return sorted(out, key=lambda m: m.energy)
