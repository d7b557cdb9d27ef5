"""The robust band model of P(success | x, z, θ), fitted by maximum likelihood on every trial.

P = γ + (1 − γ)·q(x)·exp(−½·|r / w(x)|^β),   r = θ − (a·z + b)

- γ, the chance-success floor (a lucky flip, a judge that misreads), bounded to [0, 0.49];
- q(x) ∈ (0, 1) the share of the remaining chance reached on the centre line, so the peak
  γ + (1 − γ)·q(x) stays below 1 and carries the lapses (Wichmann & Hill 2001);
- w(x) the band's half-width in θ (deg) and β ∈ [1.5, 8] its shape: 2 is Gaussian, larger
  values give the flat-topped bands real rigs (and the mock surrogate) show.

q and w are free per grid x when a sweep tests at most `PER_X_LIMIT` distinct x values (the
paper's seven), otherwise quadratic in x (logit q and log w). Intervals of the line (slope,
intercept and θ̂ at mid-z) are profile-likelihood intervals (likelihood-ratio χ²₁ cut-off); the
x interval's end points come from draws of the Laplace approximation.

Optional terms, fitted only to test the model (see analysis/checks.py): `skew` (the band wider
on one side), `curvature` (a centre line curved in z) and `peak_z` (a peak that changes with z).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from scipy import optimize, special

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.analysis.intervals import end_frequency, percentile_ci95
from flexflip_cli.analysis.law import (
    NAN_PAIR, ConfigCounts, LawFit, check_fittable, count_configs, grid_fields, mid_z_mm, onehot_x, r2_about_line,
)
from flexflip_cli.analysis.threads import one_blas_thread
from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.errors import InputError

PER_X_LIMIT = 12
FLOOR_MAX = 0.49
SHAPE_BOUNDS = (1.5, 8.0)
# A floor needs trials where the band term is negligible to be measured at all; below this
# many the floor is reported as not identified and fixed at 0 (never invented).
MIN_OFF_BAND_TRIALS = 100
OFF_BAND_LEVEL = 0.02
EXTENSIONS: tuple[str, ...] = ("skew", "curvature", "peak_z")

_P_EPS = 1e-12
_CHI2_95 = float(special.chdtri(1, 1 - 0.95))  # χ²₁'s 95 % point
_Z95 = float(special.ndtri(0.975))
_ETA_BOUND = 15.0
_LOG_W_BOUNDS = (math.log(0.05), math.log(60.0))
_EXT_BOUNDS = {"skew": (-3.0, 3.0), "curvature": (-0.5, 0.5), "peak_z": (-3.0, 3.0)}
_Z_UNIT_MM = 10.0  # peak_z is per 10 mm of z, so its scale matches the other parameters
_S_POW_MAX = 1e4
_BLOCK_ELEMENTS = 1 << 18  # probabilities of many draws, this many cells at a time (cache-sized)


def _exp_minus(v: np.ndarray) -> np.ndarray:
    return np.exp(-v)


@dataclass(frozen=True)
class XBasis:
    """How q(x) and w(x) vary with x: free per grid x ('per_x') or quadratic ('poly')."""

    kind: str
    grid_x_mm: tuple[float, ...]
    x0_mm: float
    xs_mm: float

    @property
    def size(self) -> int:
        return len(self.grid_x_mm) if self.kind == "per_x" else min(3, len(self.grid_x_mm))

    def matrix(self, x_mm: np.ndarray) -> np.ndarray:
        """(n, size) basis rows at x (mm); per-x rows pick the nearest tested x."""
        x = np.atleast_1d(np.asarray(x_mm, dtype=float))
        grid = np.asarray(self.grid_x_mm)
        if self.kind == "per_x":
            index = np.abs(x[:, None] - grid[None, :]).argmin(axis=1)
            out = np.zeros((x.size, grid.size))
            out[np.arange(x.size), index] = 1.0
            return out
        u = (x - self.x0_mm) / self.xs_mm
        return u[:, None] ** np.arange(self.size)[None, :]


@dataclass(frozen=True)
class BandModel:
    """Fitted parameters of the band (mm, deg); see the module docstring for the formula."""

    slope_deg_per_mm: float
    centre_deg: float
    z0_mm: float
    floor: float
    shape: float
    basis: XBasis
    q_coef: tuple[float, ...]
    log_width_coef: tuple[float, ...]
    skew: float = 0.0
    curvature: float = 0.0
    peak_z: float = 0.0

    @property
    def intercept_deg(self) -> float:
        """Intercept b of θ = a z + b (deg)."""
        return self.centre_deg - self.slope_deg_per_mm * self.z0_mm

    def theta_centre_deg(self, z_mm: np.ndarray | float) -> np.ndarray:
        """The band's centre line θ(z) (deg)."""
        zc = np.asarray(z_mm, dtype=float) - self.z0_mm
        return self.slope_deg_per_mm * zc + self.centre_deg + self.curvature * zc * zc

    def peak(self, x_mm: np.ndarray | float) -> np.ndarray:
        """Success probability on the centre line at x (0–1, floor included)."""
        q = special.expit(self.basis.matrix(x_mm) @ np.asarray(self.q_coef))
        return self.floor + (1.0 - self.floor) * q

    def width_deg(self, x_mm: np.ndarray | float) -> np.ndarray:
        """Band half-width in θ at x (deg)."""
        return np.exp(self.basis.matrix(x_mm) @ np.asarray(self.log_width_coef))

    def probability(self, x_mm: np.ndarray, z_mm: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
        """Modelled success probability at (x, z, θ) (mm, mm, deg)."""
        x, z, t = np.broadcast_arrays(np.asarray(x_mm, float), np.asarray(z_mm, float),
                                      np.asarray(theta_deg, float))
        design = _Design.build(x.ravel(), z.ravel(), t.ravel(), np.ones(x.size), np.zeros(x.size),
                               self.basis, self.z0_mm, active=_active_of(self))
        return design.probability(design.pack(self)).reshape(x.shape)


def _active_of(model: BandModel) -> tuple[str, ...]:
    return tuple(e for e in EXTENSIONS if getattr(model, e) != 0.0)


@dataclass(frozen=True)
class _Design:
    """Per-configuration arrays and the parameter layout of one likelihood."""

    B: np.ndarray          # (n_cfg, d) x basis
    zc: np.ndarray         # z − pivot (mm)
    theta: np.ndarray
    n: np.ndarray
    k: np.ndarray
    basis: XBasis
    z_pivot_mm: float
    active: tuple[str, ...] = ()
    min_width_deg: float = 0.05
    x_index: np.ndarray | None = None  # per-x basis: the coefficient each row of B picks

    @classmethod
    def build(cls, x, z, theta, n, k, basis: XBasis, z_pivot_mm: float,
              active: tuple[str, ...] = ()) -> _Design:
        theta = np.asarray(theta, float)
        steps = np.diff(np.unique(theta))
        # A band narrower than half the θ spacing cannot be resolved by the grid: it would
        # fit a spike through the few cells that happen to sit on the line.
        min_width = max(0.5 * float(steps.min()), 0.05) if steps.size else 0.05
        B = basis.matrix(x)
        # With a per-x basis each row of B picks one coefficient: terms that depend on x alone
        # are then computed once per x and gathered (a few values instead of one per cell).
        x_index = B.argmax(axis=1) if basis.kind == "per_x" else None
        return cls(B, np.asarray(z, float) - z_pivot_mm, theta,
                   np.asarray(n, float), np.asarray(k, float), basis, float(z_pivot_mm), active,
                   min_width, x_index)

    # Layout: a, c, γ, log β, q coefficients, log-width coefficients, then active extensions.
    @property
    def d(self) -> int:
        return self.B.shape[1]

    @property
    def n_params(self) -> int:
        return 4 + 2 * self.d + len(self.active)

    def ext_index(self, name: str) -> int:
        return 4 + 2 * self.d + self.active.index(name)

    def pack(self, m: BandModel) -> np.ndarray:
        """Parameter vector of a model, its line re-pivoted to this design's z pivot."""
        shift = self.z_pivot_mm - m.z0_mm
        c = m.centre_deg + m.slope_deg_per_mm * shift + m.curvature * shift * shift
        a = m.slope_deg_per_mm + 2.0 * m.curvature * shift
        ext = [getattr(m, e) for e in self.active]
        return np.array([a, c, m.floor, math.log(m.shape), *m.q_coef, *m.log_width_coef, *ext])

    def unpack(self, beta: np.ndarray) -> BandModel:
        d = self.d
        ext = {e: float(beta[self.ext_index(e)]) for e in self.active}
        return BandModel(float(beta[0]), float(beta[1]), self.z_pivot_mm, float(beta[2]),
                         float(math.exp(beta[3])), self.basis, tuple(map(float, beta[4:4 + d])),
                         tuple(map(float, beta[4 + d:4 + 2 * d])), **ext)

    def bounds(self) -> list[tuple[float | None, float | None]]:
        d = self.d
        return ([(None, None), (None, None), (0.0, FLOOR_MAX),
                 (math.log(SHAPE_BOUNDS[0]), math.log(SHAPE_BOUNDS[1]))]
                + [(-_ETA_BOUND, _ETA_BOUND)] * d
                + [(math.log(self.min_width_deg), _LOG_W_BOUNDS[1])] * d
                + [_EXT_BOUNDS[e] for e in self.active])

    def _ext(self, beta: np.ndarray, name: str) -> float:
        return float(beta[self.ext_index(name)]) if name in self.active else 0.0

    def _per_x(self, coef: np.ndarray, fn) -> np.ndarray:
        """fn(B @ coef) per configuration; fn evaluated once per x with a per-x basis."""
        if self.x_index is not None:
            return fn(coef)[self.x_index]
        return fn(self.B @ coef)

    def _terms(self, beta: np.ndarray):
        d = self.d
        a, c, floor, beta_shape = beta[0], beta[1], beta[2], math.exp(beta[3])
        active = self.active
        if "peak_z" in active:
            peak_z = self._ext(beta, "peak_z")
            q = special.expit(self.B @ beta[4:4 + d] + peak_z * self.zc / _Z_UNIT_MM)
        else:
            q = self._per_x(beta[4:4 + d], special.expit)
        if "curvature" in active:
            curv = self._ext(beta, "curvature")
            r = self.theta - (a * self.zc + c + curv * self.zc * self.zc)
        else:
            r = self.theta - (a * self.zc + c)
        if "skew" in active:
            skew = self._ext(beta, "skew")
            side = np.where(r >= 0.0, 0.5, -0.5)
            inv_w = np.exp(-(self.B @ beta[4 + d:4 + 2 * d] + skew * side))
        else:
            side = None
            inv_w = self._per_x(beta[4 + d:4 + 2 * d], _exp_minus)
        s = np.abs(r)
        s *= inv_w
        with np.errstate(over="ignore"):
            s_pow = s ** beta_shape
        # exp(−½ s^β) is 0 in double precision from s^β ≈ 1490 on: capping s^β above that keeps
        # P and every derivative (each a multiple of that 0) exact and finite where a trial point
        # far off the data takes s^β past the float range.
        np.minimum(s_pow, _S_POW_MAX, out=s_pow)
        e = np.exp(-0.5 * s_pow)
        band = q * e
        p = (1.0 - floor) * band
        p += floor
        return p, band, q, e, s, s_pow, r, side, floor, beta_shape

    def probability(self, beta: np.ndarray) -> np.ndarray:
        return self._terms(beta)[0]

    def probabilities(self, betas: np.ndarray) -> np.ndarray:
        """P per configuration for each row of `betas` (m, n_params): (m, n_cfg), as
        `probability` row by row, computed a block of rows at a time."""
        betas = np.atleast_2d(np.asarray(betas, dtype=float))
        out = np.empty((betas.shape[0], self.theta.size))
        rows = max(1, _BLOCK_ELEMENTS // max(self.theta.size, 1))
        block = self._probability_block if self.active else self._probability_block_factored
        for start in range(0, betas.shape[0], rows):
            out[start:start + rows] = block(betas[start:start + rows])
        return out

    @functools.cached_property
    def _factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """The distinct (z, θ) pairs and the distinct x basis rows of the configurations, each
        configuration's index into both, and whether they are the full grid in x-major order:
        (zc, θ, zθ index, basis rows, x index, grid)."""
        z_values, z_code = np.unique(self.zc, return_inverse=True)
        t_values, t_code = np.unique(self.theta, return_inverse=True)
        pairs, zt_index = np.unique(z_code * t_values.size + t_code, return_inverse=True)
        if self.x_index is not None:  # per-x basis: row j of the identity picks coefficient j
            x_index, rows = self.x_index, np.eye(self.d)
        else:  # polynomial basis: the linear term tells the x values apart
            _, first, x_index = np.unique(self.B[:, min(1, self.d - 1)], return_index=True,
                                          return_inverse=True)
            rows = self.B[first]
        zt_index, x_index = zt_index.ravel(), np.asarray(x_index).ravel()
        # The full grid, x-major (as _prediction_cells makes it): every x block holds every
        # (z, θ) pair in order, so the factors combine by broadcasting instead of gathering.
        grid = (zt_index.size == pairs.size * rows.shape[0]
                and np.array_equal(zt_index, np.tile(np.arange(pairs.size), rows.shape[0]))
                and np.array_equal(x_index, np.repeat(np.arange(rows.shape[0]), pairs.size)))
        return (z_values[pairs // t_values.size], t_values[pairs % t_values.size],
                zt_index, rows, x_index, grid)

    def _probability_block_factored(self, betas: np.ndarray) -> np.ndarray:
        """_probability_block without extensions, by factors: the residual r and |r|^β depend
        on (z, θ) alone and q and w on x alone, so the power (the costliest pass) is taken over
        the distinct (z, θ) pairs and only s^β = |r|^β · w^−β, its exponential and the affine
        map to P run over every configuration."""
        d = self.d
        zc, theta, zt_index, basis_rows, x_index, grid = self._factors
        a, c, floor = betas[:, 0:1], betas[:, 1:2], betas[:, 2:3]
        shape = np.exp(betas[:, 3:4])
        # −½ w^−β and (1 − γ)·q per distinct x, gathered per configuration. A draw far off
        # (tiny data) can take |r|^β past the float range: its band term is then exp(−∞) = 0,
        # the limit it has.
        with np.errstate(over="ignore"):
            r_pow = np.abs(theta - (a * zc + c))
            r_pow **= shape
            half_w_pow = -0.5 * np.exp(-shape * (betas[:, 4 + d:4 + 2 * d] @ basis_rows.T))
            if grid:
                band = r_pow[:, None, :] * half_w_pow[:, :, None]
            else:
                band = np.take(r_pow, zt_index, axis=1)
                band *= np.take(half_w_pow, x_index, axis=1)
        np.exp(band, out=band)
        peak = special.expit(betas[:, 4:4 + d] @ basis_rows.T)
        peak *= 1.0 - floor
        if grid:
            band *= peak[:, :, None]
            band += floor[:, :, None]
            return band.reshape(betas.shape[0], -1)
        band *= np.take(peak, x_index, axis=1)
        band += floor
        return band

    def _probability_block(self, betas: np.ndarray) -> np.ndarray:
        d = self.d
        a, c, floor = betas[:, 0:1], betas[:, 1:2], betas[:, 2:3]
        shape = np.exp(betas[:, 3:4])
        zero = np.zeros((betas.shape[0], 1))
        skew, curv, peak_z = (betas[:, self.ext_index(e)][:, None] if e in self.active else zero
                              for e in EXTENSIONS)
        per_x = self.x_index is not None

        def rows_per_x(coef: np.ndarray, fn) -> np.ndarray:
            return fn(coef)[:, self.x_index] if per_x else fn(coef @ self.B.T)

        if "peak_z" in self.active:
            q = special.expit(betas[:, 4:4 + d] @ self.B.T + peak_z * self.zc / _Z_UNIT_MM)
        else:
            q = rows_per_x(betas[:, 4:4 + d], special.expit)
        if "curvature" in self.active:
            r = self.theta - (a * self.zc + c + curv * self.zc * self.zc)
        else:
            r = self.theta - (a * self.zc + c)
        if "skew" in self.active:
            inv_w = np.exp(-(betas[:, 4 + d:4 + 2 * d] @ self.B.T
                             + skew * np.where(r >= 0.0, 0.5, -0.5)))
        else:
            inv_w = rows_per_x(betas[:, 4 + d:4 + 2 * d], _exp_minus)
        # band = q·exp(−½ s^β) with s = |r|/w, then P = γ + (1 − γ)·band, in place: a block
        # holds a quarter of a million cells, and each pass over them is what this costs.
        band = np.abs(r, out=r)
        band *= inv_w
        band **= shape
        band *= -0.5
        np.exp(band, out=band)
        band *= q
        band *= 1.0 - floor
        band += floor
        return band

    def _partials(self, beta: np.ndarray):
        """P and its partial derivatives per configuration, by parameter group."""
        p, band, q, e, s, s_pow, r, side, floor, bs = self._terms(beta)
        scale = 1.0 - floor
        with np.errstate(divide="ignore", invalid="ignore"):
            # A = band term, dA/ds = −½ β s^(β−1)·A and ds/dr = s/r, so
            # dP/dr = −½ β s^β A (1 − γ) / r and dP/dlog w = ½ β s^β A (1 − γ).
            half_beta_pow = (0.5 * bs * scale) * s_pow * band
            dP_dr = np.where(r != 0, -half_beta_pow / r, 0.0)
            log_s = np.log(s)
            log_s[s <= 0] = 0.0
        dP_dlogw = half_beta_pow
        dP_deta = scale * e * q * (1.0 - q)
        line = [dP_dr * (-self.zc), -dP_dr, 1.0 - band, -half_beta_pow * log_s]
        ext = {"skew": (lambda: dP_dlogw * side), "curvature": (lambda: dP_dr * (-self.zc * self.zc)),
               "peak_z": (lambda: dP_deta * self.zc / _Z_UNIT_MM)}
        return p, line, dP_deta, dP_dlogw, [ext[name]() for name in self.active]

    def probability_and_jacobian(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P per configuration and ∂P/∂β (n_cfg × n_params)."""
        p, line, dP_deta, dP_dlogw, ext = self._partials(beta)
        jac = np.column_stack(line + [dP_deta[:, None] * self.B, dP_dlogw[:, None] * self.B]
                              + ext)
        return p, jac

    def nll(self, beta: np.ndarray) -> float:
        p = np.clip(self.probability(beta), _P_EPS, 1.0 - _P_EPS)
        return -float(np.sum(self.k * np.log(p) + (self.n - self.k) * np.log1p(-p)))

    @functools.cached_property
    def _n_fail(self) -> np.ndarray:
        return self.n - self.k

    def nll_and_grad(self, beta: np.ndarray) -> tuple[float, np.ndarray]:
        # The optimiser's hot path (about a thousand calls a fit): the gradient is assembled
        # from g = ∂nll/∂P and the partials of _partials without forming the Jacobian (a sum
        # per x with a per-x basis), with as few array passes as the formulas allow.
        p, band, q, e, s, s_pow, r, side, floor, bs = self._terms(beta)
        np.minimum(np.maximum(p, _P_EPS, out=p), 1.0 - _P_EPS, out=p)  # np.clip, cheaper
        k, n_fail = self.k, self._n_fail
        one_minus_p = 1.0 - p
        nll = -float(np.dot(k, np.log(p)) + np.dot(n_fail, np.log1p(-p)))
        g = n_fail / one_minus_p
        g -= k / p
        scale = 1.0 - floor
        g_half_pow = (0.5 * bs * scale) * s_pow
        g_half_pow *= band
        g_half_pow *= g                                        # g·∂P/∂log w
        with np.errstate(divide="ignore", invalid="ignore"):
            g_dr = np.negative(g_half_pow)
            g_dr /= r                                          # g·∂P/∂r
            log_s = np.log(s)
        if not s.all():  # s = |r|/w is 0 on the centre line, where ∂P/∂r = 0
            g_dr[r == 0] = 0.0
            log_s[s <= 0] = 0.0
        g_deta = scale * band
        g_deta *= 1.0 - q
        g_deta *= g                                            # g·∂P/∂η
        d = self.d
        grad = np.empty(self.n_params)
        grad[0] = -np.dot(g_dr, self.zc)
        grad[1] = -g_dr.sum()
        grad[2] = g.sum() - np.dot(g, band)
        grad[3] = -np.dot(g_half_pow, log_s)
        grad[4:4 + d] = self._sum_per_basis(g_deta)
        grad[4 + d:4 + 2 * d] = self._sum_per_basis(g_half_pow)
        for name in self.active:
            if name == "skew":
                value = np.dot(g_half_pow, side)
            elif name == "curvature":
                value = -np.dot(g_dr, self.zc * self.zc)
            else:
                value = np.dot(g_deta, self.zc) / _Z_UNIT_MM
            grad[self.ext_index(name)] = value
        return nll, grad

    def _sum_per_basis(self, values: np.ndarray) -> np.ndarray:
        """values @ B: with a per-x basis, the sum of the values at each x."""
        if self.x_index is not None:
            return np.bincount(self.x_index, weights=values, minlength=self.d)
        return values @ self.B

    def fisher_information(self, beta: np.ndarray) -> np.ndarray:
        """Expected information Σ n·(∂P/∂β)(∂P/∂β)ᵀ / (P(1−P)) of the binomial likelihood."""
        p, jac = self.probability_and_jacobian(beta)
        p = np.clip(p, 1e-9, 1.0 - 1e-9)
        return jac.T @ (jac * (self.n / (p * (1.0 - p)))[:, None])

    def minimise(self, start: np.ndarray, fixed: dict[int, float] | None = None,
                 maxiter: int = 3000, ftol: float = 1e-11, scale: np.ndarray | None = None):
        """L-BFGS-B from `start`; `fixed` pins parameters (index → value) by equal bounds.

        The optimiser works on the parameters scaled by the square root of their expected
        information at the start (Jacobi preconditioning; bounds scale with them and stay a
        box): the raw parameters differ in curvature by orders of magnitude (a line's slope per
        mm against a width's log), which made L-BFGS-B take several hundred steps and stop
        short on flat valleys (`scale` gives that scaling instead, for fits near one point).
        The result's x, fun and jac are in the raw parameters.
        """
        bounds = self.bounds()
        x0 = np.asarray(start, dtype=float).copy()
        for i, value in (fixed or {}).items():
            bounds[i] = (value, value)
            x0[i] = value
        lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds])
        hi = np.array([np.inf if b[1] is None else b[1] for b in bounds])
        x0 = np.clip(x0, lo, hi)
        scale = self._scale(x0) if scale is None else scale

        def scaled(v: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = self.nll_and_grad(v / scale)
            grad /= scale
            return value, grad

        res = optimize.minimize(scaled, x0 * scale, jac=True, method="L-BFGS-B",
                                bounds=list(zip(lo * scale, hi * scale)),
                                options={"maxiter": maxiter, "ftol": ftol, "gtol": 1e-6,
                                         "maxcor": 20})
        # Back to the raw parameters; a pinned one exactly at its value.
        res.x = np.where(lo == hi, lo, np.clip(res.x / scale, lo, hi))
        res.jac = np.asarray(res.jac) * scale
        return res

    def _scale(self, beta: np.ndarray) -> np.ndarray:
        """√(expected information) of each parameter at β (1 where it is not positive)."""
        info = np.diag(self.fisher_information(beta))
        ok = np.isfinite(info) & (info > 0)
        return np.where(ok, np.sqrt(np.where(ok, info, 1.0)), 1.0)


@dataclass(frozen=True)
class LineProfile:
    """A profile-likelihood 95 % interval of one quantity of the line, and how it was found."""

    estimate: float
    ci95: tuple[float, float]
    method: str


@dataclass(frozen=True)
class BandFit:
    """The band model's law (same keys as the threshold method) plus the fitted model."""

    law: LawFit
    model: BandModel
    covariance: np.ndarray
    neg_log_likelihood: float
    converged: bool
    configs: ConfigCounts
    floor_identified: bool
    floor_note: str
    floor_ci95: tuple[float, float]
    off_band_trials: int
    draws: np.ndarray | None = field(default=None, repr=False)
    # P(success) of every tested configuration under each draw (n_draws, n_configs), aligned
    # with `configs`: what the threshold method's parametric bootstrap draws trials from.
    draw_probabilities: np.ndarray | None = field(default=None, repr=False)
    design: _Design | None = field(default=None, repr=False)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    def predicted(self) -> np.ndarray:
        """Modelled P(success) of every tested configuration, aligned with `configs`."""
        return self.model.probability(self.configs.x_mm, self.configs.z_mm, self.configs.theta_deg)

    def model_json(self) -> dict[str, object]:
        """The `model` object of `fit --json`: floor, shape, per-x peak and width."""
        grid = self.configs.grid_x_mm
        return {
            "formula": "P = floor + (1 - floor) * q(x) * exp(-0.5 * |(theta - a z - b) / w(x)|^shape)",
            "floor": _num(self.model.floor) if self.floor_identified else None,
            "floor_ci95": [_num(v) for v in self.floor_ci95] if self.floor_identified else None,
            "floor_identified": self.floor_identified,
            "floor_note": self.floor_note,
            "off_band_trials": self.off_band_trials,
            "shape": _num(self.model.shape),
            "x_basis": self.model.basis.kind,
            "peak_per_x": {f"{x:g}": _num(float(v)) for x, v in zip(grid, self.model.peak(grid))},
            "lapse_per_x": {f"{x:g}": _num(1.0 - float(v))
                            for x, v in zip(grid, self.model.peak(grid))},
            "width_deg_per_x": {f"{x:g}": _num(float(v))
                                for x, v in zip(grid, self.model.width_deg(grid))},
            "neg_log_likelihood": self.neg_log_likelihood,
            "converged": self.converged,
        }

    def to_json(self) -> dict[str, object]:
        """`flexflip fit --method band --json`: the law keys plus `model`."""
        out = self.law.to_json()
        out["model"] = self.model_json()
        return out


def _num(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _x_basis(grid_x: np.ndarray) -> XBasis:
    kind = "per_x" if grid_x.size <= PER_X_LIMIT else "poly"
    return XBasis(kind, tuple(map(float, grid_x)), float(grid_x.mean()),
                  float(max(np.ptp(grid_x) / 2.0, 1.0)))


def _starts(configs: ConfigCounts, design: _Design) -> list[np.ndarray]:
    """Initial vectors: lines through the successes and through the best configurations."""
    d = design.d
    rate = configs.rate
    starts = []
    low = rate[rate < 0.5]
    floor0 = float(np.clip(low.mean(), 0.0, 0.3)) if low.size else 0.0
    for weights in (np.where(rate >= 0.5 * rate.max(), configs.n, 0.0), configs.k.astype(float)):
        if weights.sum() <= 0 or np.ptp(design.zc[weights > 0]) == 0:
            continue
        a, c = np.polynomial.polynomial.polyfit(design.zc, design.theta, 1, w=np.sqrt(weights))[::-1]
        resid = design.theta - a * design.zc - c
        sd = math.sqrt(max(float(np.average(resid ** 2, weights=weights)), 0.25))
        peak = min(max(float(rate.max()), 0.05), 0.95)
        for width in (sd, 0.5 * sd):
            for floor in sorted({0.0, floor0}):
                beta = np.zeros(design.n_params)
                beta[:4] = (a, c, floor, math.log(2.0))
                beta[4:4 + d] = _basis_const(design, special.logit(peak))
                beta[4 + d:4 + 2 * d] = _basis_const(design, math.log(width))
                starts.append(beta)
    if not starts:
        raise InputError("no successes spread over z: the band model has nothing to fit")
    return starts


def _basis_const(design: _Design, value: float) -> np.ndarray:
    """Coefficients giving the same value at every x."""
    out = np.zeros(design.d)
    if design.basis.kind == "per_x":
        out[:] = value
    else:
        out[0] = value
    return out



def fit_band_model(configs: ConfigCounts, *, active: tuple[str, ...] = (),
                   start: BandModel | None = None, floor_fixed: float | None = None,
                   z_pivot_mm: float | None = None) -> tuple[_Design, np.ndarray, float, bool]:
    """Maximum-likelihood parameters of the band (with `active` extensions) on counts."""
    grid_x = configs.grid_x_mm
    basis = start.basis if start is not None else _x_basis(grid_x)
    z0 = float(np.average(configs.z_mm, weights=configs.n)) if z_pivot_mm is None else z_pivot_mm
    design = _Design.build(configs.x_mm, configs.z_mm, configs.theta_deg, configs.n, configs.k,
                           basis, z0, active)
    fixed = {2: floor_fixed} if floor_fixed is not None else None
    starts = [design.pack(start)] if start is not None else _starts(configs, design)
    if len(starts) > 2:
        # A short run from every start, then full fits from the two best: the band's
        # likelihood has far-off local optima (a steep line through chance successes) that
        # the starting value alone does not tell apart. The short runs only rank the starts, so
        # they stop at a looser relative tolerance (1e-8 of the value, about 1e-3 on a million
        # trials, far below the gaps between optima).
        short = [design.minimise(s, fixed, maxiter=60, ftol=1e-8) for s in starts]
        starts = [r.x for r in sorted(short, key=lambda r: r.fun)[:2]]
    best = None
    for s in starts:
        res = design.minimise(s, fixed)
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    # L-BFGS-B may stop on "abnormal termination in line search" at an optimum; the projected
    # gradient is what tells.
    converged = bool(best.success) or _projected_gradient(design, best.x, best.jac) < 1e-2
    return design, best.x, float(best.fun), converged


def _projected_gradient(design: _Design, beta: np.ndarray, grad: np.ndarray) -> float:
    g = np.asarray(grad, dtype=float).copy()
    for i, (lo, hi) in enumerate(design.bounds()):
        if lo is not None and beta[i] <= lo + 1e-9 and g[i] > 0:
            g[i] = 0.0
        if hi is not None and beta[i] >= hi - 1e-9 and g[i] < 0:
            g[i] = 0.0
    return float(np.max(np.abs(g))) if g.size else 0.0


def _covariance(design: _Design, beta: np.ndarray, floor_fixed: bool) -> np.ndarray:
    """Inverse expected information; parameters pinned at a bound get zero variance."""
    info = design.fisher_information(beta)
    free = np.ones(beta.size, dtype=bool)
    if floor_fixed:
        free[2] = False
    for i, (lo, hi) in enumerate(design.bounds()):
        if i == 2:
            continue  # the floor at 0 is a real estimate; its draws are clipped at the bound
        if (lo is not None and beta[i] <= lo + 1e-9) or (hi is not None and beta[i] >= hi - 1e-9):
            free[i] = False
    cov = np.zeros((beta.size, beta.size))
    sub = info[np.ix_(free, free)]
    cov[np.ix_(free, free)] = np.linalg.pinv(sub, hermitian=True)
    return cov


def _profile_ci(design: _Design, beta_hat: np.ndarray, nll_hat: float, index: int,
                cov: np.ndarray, fixed: dict[int, float] | None = None,
                ) -> tuple[tuple[float, float], bool]:
    """Profile-likelihood 95 % interval of parameter `index`: 2Δℓ = χ²₁(0.95) on each side.

    Each end is found by the secant method on the signed root of the deviance, which is close
    to linear in the parameter, so two or three constrained fits usually settle it. Each
    constrained fit starts where the Laplace approximation puts the other parameters given
    this one (β̂ + cov[:, i] / cov[i, i] · (v − β̂ᵢ), moved on from the last fit): with the
    line pivoted far from the data (the intercept at z = 0) slope and intercept are almost
    collinear, and moving the intercept alone would start the fit with the band off the data.
    """
    est = float(beta_hat[index])
    target = math.sqrt(_CHI2_95)
    var = float(cov[index, index])
    se = math.sqrt(var) if math.isfinite(var) and var > 0 else math.nan
    step0 = se if math.isfinite(se) and se > 0 else max(abs(est) * 0.01, 0.01)
    shift = cov[:, index] / var if math.isfinite(se) and se > 0 else np.zeros(beta_hat.size)
    shift = np.where(np.isfinite(shift), shift, 0.0)
    shift[index] = 1.0
    for i in (fixed or {}):
        shift[i] = 0.0
    lo_b, hi_b = design.bounds()[index]
    scale = design._scale(beta_hat)  # one scaling for every constrained fit near β̂
    ok = True
    ends = []
    for sign in (-1.0, 1.0):
        warm = beta_hat.copy()
        bound = lo_b if sign < 0 else hi_b

        def signed_root(v: float) -> float:
            nonlocal warm
            start = warm + shift * (v - warm[index])
            res = design.minimise(start, {**(fixed or {}), index: v}, scale=scale)
            if np.all(np.isfinite(res.x)):
                warm = res.x
            return math.sqrt(max(2.0 * (res.fun - nll_hat), 0.0))

        prev_v, prev_r = est, 0.0
        v = est + sign * target * step0
        end = math.nan
        for _ in range(10):
            if bound is not None and sign * (v - bound) >= 0:
                v = bound
            r = signed_root(v)
            if abs(r - target) < 5e-3:
                end = v
                break
            if v == bound and r < target:
                end = v  # the interval reaches the parameter's bound
                break
            if r <= prev_r + 1e-9:
                # Flat or non-monotone: step further out instead of extrapolating.
                prev_v, prev_r, v = v, r, v + sign * 2.0 * abs(v - est)
                continue
            v_next = v + (target - r) * (v - prev_v) / (r - prev_r)
            prev_v, prev_r, v = v, r, v_next
        if not math.isfinite(end):
            ok = False
        ends.append(float(end))
    return (min(ends), max(ends)), ok


def _line_profile(configs: ConfigCounts, model: BandModel, z_ref_mm: float | None,
                  fixed_floor: bool, nll_hat: float) -> LineProfile:
    """Profile interval of the slope (z_ref None) or of the line's θ at z_ref (deg)."""
    pivot = model.z0_mm if z_ref_mm is None else z_ref_mm
    design = _Design.build(configs.x_mm, configs.z_mm, configs.theta_deg, configs.n, configs.k,
                           model.basis, pivot)
    beta = design.pack(model)
    fixed = {2: model.floor} if fixed_floor else None
    cov = _covariance(design, beta, fixed_floor)
    index = 0 if z_ref_mm is None else 1
    se = math.sqrt(max(cov[index, index], 0.0))
    ci, ok = _profile_ci(design, beta, nll_hat, index, cov, fixed)
    if ok:
        return LineProfile(float(beta[index]), ci, "profile likelihood")
    return LineProfile(float(beta[index]), (beta[index] - _Z95 * se, beta[index] + _Z95 * se),
                       "Wald (profile did not close)")


@one_blas_thread
def band_fit(df: pd.DataFrame | ConfigCounts, threshold: float = DEFAULT_THRESHOLD,
             x_fraction: float = DEFAULT_X_FRACTION, *, n_draws: int = 1000,
             seed: int = 0, slope_and_mid_only: bool = False) -> BandFit:
    """Fit the robust band model; profile-likelihood CIs of the line (when n_draws > 0).

    The x interval applies the threshold rule to the model's predicted feasible configurations
    (P ≥ threshold on the tested cells); its end points' spread comes from `n_draws` draws of
    the Laplace approximation of the parameters. With `slope_and_mid_only` the intercept's and
    the floor's profile intervals are not computed (NaN, and said in ci_note): the threshold
    method's output and the methods' agreement check use the slope's and θ̂(mid-z)'s alone; nor
    are the x end points' (NaN, empty frequencies): the draws are kept at the tested
    configurations only, for the threshold method's bootstrap.
    """
    configs = df if isinstance(df, ConfigCounts) else count_configs(df)
    check_fittable(configs)
    design, beta, nll, converged = fit_band_model(configs)
    model = design.unpack(beta)
    band_term = (model.probability(configs.x_mm, configs.z_mm, configs.theta_deg) - model.floor) \
        / max(1.0 - model.floor, 1e-12)
    off_band = int(configs.n[band_term < OFF_BAND_LEVEL].sum())
    floor_identified = off_band >= MIN_OFF_BAND_TRIALS
    if floor_identified:
        floor_note = f"fitted from {off_band} off-band trials"
    else:
        floor_note = (f"not identified: {off_band} off-band trials (< {MIN_OFF_BAND_TRIALS}); "
                      "fitted with no floor")
        design, beta, nll, converged = fit_band_model(configs, start=replace(model, floor=0.0),
                                                      floor_fixed=0.0)
        model = design.unpack(beta)
    cov = _covariance(design, beta, not floor_identified)
    grid_x = configs.grid_x_mm
    p_hat = design.probability(beta)
    # The model predicts every cell of the grid the trials span, tested or not (an adaptive
    # sweep tests few of them): the x interval counts predicted-feasible cells over that grid.
    cells = _prediction_cells(configs)
    cell_design = _Design.build(*cells, np.ones(cells[0].size), np.zeros(cells[0].size),
                                design.basis, design.z_pivot_mm)
    onehot = onehot_x(ConfigCounts(cells[0], cells[1], cells[2], np.ones(cells[0].size, np.int64),
                                   np.zeros(cells[0].size, np.int64)))
    p_cells = cell_design.probability(beta)
    per_x = (p_cells >= threshold).astype(float) @ onehot
    lo, hi = x_interval_from_counts(per_x, x_fraction)
    x_interval = (float(grid_x[lo]), float(grid_x[hi])) if lo >= 0 else NAN_PAIR

    z_mid = mid_z_mm(configs)
    slope_ci = intercept_ci = mid_ci = NAN_PAIR
    floor_ci = NAN_PAIR
    x_ci = (NAN_PAIR, NAN_PAIR)
    x_freq: tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...]] = ((), ())
    draws = draw_p = None
    ci_method = ""
    if n_draws > 0:
        z_refs = (None, z_mid) if slope_and_mid_only else (None, 0.0, z_mid)
        profiles = {z_ref: _line_profile(configs, model, z_ref, not floor_identified, nll)
                    for z_ref in z_refs}
        slope_ci, mid_ci = profiles[None].ci95, profiles[z_mid].ci95
        if not slope_and_mid_only:
            intercept_ci = profiles[0.0].ci95
        ci_method = ", ".join(sorted({p.method for p in profiles.values()}))
        if floor_identified and not slope_and_mid_only:
            floor_ci, _ = _profile_ci(design, beta, nll, 2, cov)
        rng = np.random.default_rng(seed)
        draws = _laplace_draws(design, beta, cov, n_draws, rng)
        if slope_and_mid_only:
            # The threshold method's bootstrap needs the draws at the tested configurations
            # alone; the x end points' spread over the whole grid is the band method's output.
            draw_p = design.probabilities(draws)
        else:
            p_draws = cell_design.probabilities(draws)
            at_configs = _cell_index(cells, configs)
            draw_p = p_draws if at_configs is None else np.ascontiguousarray(p_draws[:, at_configs])
            lo_d, hi_d = x_interval_from_counts((p_draws >= threshold).astype(float) @ onehot,
                                                x_fraction)
            x_lo_d = np.where(lo_d >= 0, grid_x[np.clip(lo_d, 0, None)], np.nan)
            x_hi_d = np.where(hi_d >= 0, grid_x[np.clip(hi_d, 0, None)], np.nan)
            x_ci = (percentile_ci95(x_lo_d), percentile_ci95(x_hi_d))
            x_freq = (end_frequency(x_lo_d, grid_x), end_frequency(x_hi_d, grid_x))
    observed_feasible = configs.rate >= threshold
    r2, resid_sd = r2_about_line(configs.z_mm[observed_feasible],
                                 configs.theta_deg[observed_feasible],
                                 model.slope_deg_per_mm, model.intercept_deg)
    law = LawFit(
        method="band",
        n_feasible=int((p_cells >= threshold).sum()),
        slope_deg_per_mm=model.slope_deg_per_mm,
        intercept_deg=model.intercept_deg,
        r2=r2,
        slope_ci95=slope_ci,
        intercept_ci95=intercept_ci,
        x_interval_mm=x_interval,
        x_interval_ci95_mm=x_ci,
        residual_sd_deg=resid_sd,
        **grid_fields(configs, threshold, x_fraction, per_x),
        theta_mid_ci95=mid_ci,
        ci_method=(f"{ci_method} (χ²₁ cut-off); x end points from {n_draws} Laplace draws"
                   if n_draws > 0 else ""),
        ci_note=("intervals not computed (--n-boot 0)" if n_draws <= 0 else
                 "intercept, floor and x end-point intervals not computed (slope and θ̂ at "
                 "mid-z only)"
                 if slope_and_mid_only else None),
        x_end_frequency=x_freq,
    )
    return BandFit(law=law, model=model, covariance=cov, neg_log_likelihood=nll,
                   converged=converged, configs=configs, floor_identified=floor_identified,
                   floor_note=floor_note, floor_ci95=floor_ci, off_band_trials=off_band,
                   draws=draws, design=design, draw_probabilities=draw_p)


MAX_PREDICTION_CELLS = 50_000


def _prediction_cells(configs: ConfigCounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (x, z, θ) of the grid spanned by the tested values; the tested cells alone where
    that grid would be far larger than what was tested (scattered values from a CSV)."""
    axes = [np.unique(v) for v in (configs.x_mm, configs.z_mm, configs.theta_deg)]
    size = int(np.prod([a.size for a in axes]))
    if size == configs.n.size or size > max(MAX_PREDICTION_CELLS, 4 * configs.n.size):
        return configs.x_mm, configs.z_mm, configs.theta_deg
    x, z, t = np.meshgrid(*axes, indexing="ij")
    return x.ravel(), z.ravel(), t.ravel()


def _cell_index(cells: tuple[np.ndarray, np.ndarray, np.ndarray],
                configs: ConfigCounts) -> np.ndarray | None:
    """Index of each tested configuration among the prediction cells (None: they are the same)."""
    if cells[0] is configs.x_mm:
        return None
    # The cells are the full grid of the tested axes, x-major (np.meshgrid 'ij', raveled).
    axes = [np.unique(v) for v in cells]
    ix, iz, it = (np.searchsorted(a, v) for a, v in zip(axes, (configs.x_mm, configs.z_mm,
                                                                  configs.theta_deg)))
    return (ix * axes[1].size + iz) * axes[2].size + it


def _laplace_draws(design: _Design, beta: np.ndarray, cov: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Parameter draws from N(β̂, cov), clipped into the parameters' bounds."""
    draws = rng.multivariate_normal(beta, cov, size=n, method="eigh")
    lo = np.array([-np.inf if b[0] is None else b[0] for b in design.bounds()])
    hi = np.array([np.inf if b[1] is None else b[1] for b in design.bounds()])
    return np.clip(draws, lo, hi)
