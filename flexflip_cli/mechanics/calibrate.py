"""Maximum-likelihood calibration of the mechanics outcome model's hand parameters to a run.

The model (simulator.MechanicsOutcome.decide) draws Gaussian noise on the commanded x, z (σ_p,
`position_noise_mm`), θ (σ_a, `angle_noise_deg`) and p2 (`pressure_noise_mpa`), builds finger
#2's tip path and succeeds when every geometric test passes and the stored energy beats the flip
energy E0 times a log-normal factor (log-sd 0.5). Its success probability at a configuration is
the Gaussian average of that indicator. Estimated here, for every configuration of the run:

    P(x, z, θ) = Σ_k w_k Σ_j W_j(θ; σ_a) · [G_σp ∗ S_jk](X_b, Z_b)

- The hand parameters the paper does not give (base offset b_o and depth b_d) only translate the
  path: in the strip frame it is (X_b, Z_b) + R(θ')·r(p), with the base of finger #2 at
  X_b = x − cos θ' b_o − sin θ' b_d, Z_b = z + sin θ' b_o − cos θ' b_d. So for each noisy angle θ'
  (slices j of `slice_deg`) and pressure (Gauss–Hermite nodes k) one map S_jk over (X_b, Z_b)
  holds the model's whole verdict, computed once: the row (depth below first contact) decides
  `no_contact` / `stuck_on_table` against the compliance, the landing and lift-off points
  `no_contact` / `tip_not_pocketed`, the elastica along the rest of the path `lost_contact`, and
  the energy the flip (its log-normal scatter integrated exactly: Φ(ln(E/E0)/0.5)).
- The position noise is isotropic in (x, z), so averaging over it is a Gaussian blur of S_jk
  (σ_p / cell), read at the base position the nominal configuration puts it; the angle noise
  weights each slice by its exact Gaussian mass W_j.

Why not Monte Carlo of `decide` itself: its indicator makes the likelihood a step function of
the parameters. Here every parameter enters smoothly (a blur width, slice weights, a read-out
position, a fractional row cut for the compliance, Φ for the flip energy), so a quasi-Newton
optimiser (L-BFGS-B) and a finite-difference Hessian apply. The discretisation (cells of
`grid_mm`, slices of `slice_deg`) is the approximation; tests/test_calibrate_model.py compares
its probabilities with the simulator's own success frequencies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

# scipy is imported where the fit uses it: a run or profile refused for bad input, most of what
# the command checks, does not wait for it.
from flexflip_cli.analysis.law import ConfigCounts, count_configs
from flexflip_cli.mechanics.config import MechanicsConfig

# The parameters fitted, the profile table each lives in, and their units.
FITTED: tuple[str, ...] = ("base_offset_mm", "base_depth_mm", "compliance_mm", "flip_energy_n_mm",
                           "position_noise_mm", "angle_noise_deg")
TABLE: dict[str, str] = {"base_offset_mm": "hand", "base_depth_mm": "hand", "compliance_mm": "mechanics",
                         "flip_energy_n_mm": "mechanics", "position_noise_mm": "mechanics",
                         "angle_noise_deg": "mechanics"}
# Positive parameters are fitted on a log scale (intervals stay positive); the offsets as they are.
LOG_SCALE: frozenset[str] = frozenset({"compliance_mm", "flip_energy_n_mm", "position_noise_mm", "angle_noise_deg"})
FLIP_LOG_SD = 0.5  # the simulator's log-normal scatter of the flip energy (fixed there, not a profile key)
PATH_NODES = 240  # the simulator's path resolution
# A success where the model gives probability 0 (or a failure at 1) would make the likelihood
# −∞ and the fit meaningless; probabilities are kept in [ε, 1 − ε], a floor far below any rate
# a run can resolve (1 in 10⁹ trials).
EPS = 1e-9


# Per-configuration trials and successes of a run: the analysis' own counts.
Counts = ConfigCounts


@dataclass
class _Slice:
    """The model's verdict over base positions for one noisy angle and pressure."""

    zr_min: float  # lowest point of the path relative to the base (mm)
    col0: int  # X_b of column m is (col0 + m + 0.5) · grid
    geometry: np.ndarray  # rows × cols: fraction of the cell that passes the landing tests × (μ ok)
    log_energy: np.ndarray  # rows × cols: ln of the stored energy the flip test compares (N·mm)


@dataclass
class _Layout:
    """The slices of angles j_lo … j_hi (each with every pressure, in that order) side by side in
    one map, each between `pad` columns of zeros: layer i = (angle j_lo + i // K, pressure i % K)
    starts at column off[i]; its own map's column m is column off[i] + pad + m."""

    j_lo: int
    j_hi: int
    pad: int
    off: np.ndarray  # per layer (float, for the read-out)
    width: np.ndarray  # per layer: its columns and both paddings
    zr_min: np.ndarray  # per layer
    col0: np.ndarray  # per layer (float)
    geometry: np.ndarray  # rows × all columns (0 in the padding)
    log_energy: np.ndarray  # rows × all columns (−∞ in the padding)


@dataclass
class _Pairs:
    """The (angle slice j, configuration) pairs an angle noise σ_a weighs in, slice-major."""

    sigma: float
    j_lo: int
    j_hi: int
    j: np.ndarray  # slice, from j_lo
    config: np.ndarray  # index into the counts
    weight: np.ndarray  # the noise's mass in the slice
    cos: np.ndarray  # of the slice's angle
    sin: np.ndarray
    x: np.ndarray  # the configuration's commanded x and z (mm)
    z: np.ndarray


@dataclass
class OutcomeLikelihood:
    """P(success) of the mechanics model at a run's configurations as a smooth function of FITTED."""

    config: MechanicsConfig
    counts: Counts
    grid_mm: float = 0.4
    slice_deg: float = 0.25
    compliance_max_mm: float = 12.0
    n_pressure: int | None = None
    _slices: dict[tuple[int, int], _Slice] = field(default_factory=dict, repr=False)
    _layout_cache: _Layout | None = field(default=None, repr=False)
    _pairs_cache: _Pairs | None = field(default=None, repr=False)
    _blur_key: tuple[float, float, float] | None = field(default=None, repr=False)
    _blur_map: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from flexflip_cli.mechanics.simulator import MechanicsOutcome

        self._model = MechanicsOutcome(self.config)
        self.rows = int(math.ceil(self.compliance_max_mm / self.grid_mm))
        s = self.config.pressure_noise_mpa
        # Each pressure node costs a full set of maps. On the paper's rig (0.005 MPa) three
        # Gauss–Hermite nodes instead of the nominal pressure moved the log-likelihood of a
        # 9100-trial run by 0.05 (the noise shifts only where the ramp ends, after landing), so
        # small pressure noise is left out and larger noise integrated over three nodes.
        n_pressure = self.n_pressure if self.n_pressure is not None else (3 if s > 0.01 else 1)
        if s > 0 and n_pressure > 1:
            nodes, weights = np.polynomial.hermite_e.hermegauss(n_pressure)
            self._pressures = np.maximum(self.config.p2_mpa + s * nodes, 0.0)
            self._p_weights = weights / weights.sum()
        else:
            self._pressures, self._p_weights = np.array([self.config.p2_mpa]), np.array([1.0])

    # --- the maps ---------------------------------------------------------------------------

    def _relative_path(self, theta_deg: float, p2_mpa: float) -> tuple[np.ndarray, np.ndarray]:
        """Finger #2's tip path relative to its base, rotated by θ (mm): r(p) of the docstring."""
        g = replace(self.config.finger, base_offset_mm=0.0, base_depth_mm=0.0)
        p = np.linspace(0.0, p2_mpa, PATH_NODES)
        xh, zh, _ = g.tip_in_hand(2, p)
        t = math.radians(theta_deg)
        c, s = math.cos(t), math.sin(t)
        return c * xh + s * zh, -s * xh + c * zh

    def _slice(self, j: int, k: int) -> _Slice:
        key = (j, k)
        if key not in self._slices:
            self._slices[key] = self._build_slice(j * self.slice_deg, float(self._pressures[k]))
        return self._slices[key]

    def _build_slice(self, theta_deg: float, p2_mpa: float) -> _Slice:
        c, h = self.config, self.grid_mm
        xr, zr = self._relative_path(theta_deg, p2_mpa)
        zr_min = float(zr.min())
        pen = (np.arange(self.rows) + 0.5) * h  # row i: the path's lowest point pen_i below the table
        zb = -zr_min - pen
        below = (zb[:, None] + zr[None, :]) <= 0.0
        first = np.argmax(below, axis=1)
        last = PATH_NODES - 1 - np.argmax(below[:, ::-1], axis=1)
        # Landing tests per row: lift-off at X ≥ 0 and landing at most pocket_delta inside the tip.
        lo = -xr[last]
        hi = c.pocket_delta_mm - xr[first]
        col0 = int(math.floor(float(lo.min()) / h)) - 1
        ncols = max(1, int(math.ceil(float(hi.max()) / h)) + 1 - col0)
        left = (col0 + np.arange(ncols)) * h
        frac = np.clip(np.minimum(hi[:, None], left[None, :] + h) - np.maximum(lo[:, None], left[None, :]), 0.0, h) / h
        geometry = np.zeros((self.rows, ncols))
        log_energy = np.full((self.rows, ncols), -np.inf)
        xb_centre = left + 0.5 * h
        for i in range(self.rows):
            cols = np.flatnonzero(frac[i] > 0)
            if cols.size == 0:
                continue
            xb = xb_centre[cols]
            after = slice(int(last[i]), None)
            xs = xb[:, None] + xr[None, after]
            zs = np.maximum(zb[i] + zr[after], 0.0)
            delta = np.maximum(xb + xr[first[i]], 0.0)
            ell = c.flexed_length_mm - delta
            xe = (c.flexed_length_mm - xs) / ell[:, None]
            ze = np.broadcast_to(zs[None, :], xe.shape) / ell[:, None]
            pts = np.stack([xe.ravel(), ze.ravel()], axis=1)
            mu = self._model._mu(pts).reshape(xe.shape)
            energy = self._model._energy(pts).reshape(xe.shape)
            mu_need = mu[:, 1:].max(axis=1) if mu.shape[1] > 1 else np.zeros(len(cols))
            e_n_mm = energy.max(axis=1) * c.rigidity_n_mm2 / ell
            ok = ~(mu_need > c.friction_mu)
            geometry[i, cols] = frac[i, cols] * ok
            with np.errstate(divide="ignore"):
                log_energy[i, cols] = np.log(np.maximum(e_n_mm, 0.0))
        return _Slice(zr_min, col0, geometry, log_energy)

    # --- the probability ---------------------------------------------------------------------

    def probability(self, values: dict[str, float]) -> np.ndarray:
        """P(success) at each configuration of `counts` for these FITTED values."""
        from scipy import ndimage

        v = {name: float(values[name]) for name in FITTED}
        h = self.grid_mm
        sp = v["position_noise_mm"]
        pairs = self._pairs(v["angle_noise_deg"])
        pad = int(math.ceil(5.0 * sp / h)) + 2
        lay = self._layout(pairs.j_lo, pairs.j_hi, pad)
        blurred = self._blurred(lay, sp, v["compliance_mm"], v["flip_energy_n_mm"])
        mx = pairs.x - pairs.cos * v["base_offset_mm"] - pairs.sin * v["base_depth_mm"]
        mz = pairs.z + pairs.sin * v["base_offset_mm"] - pairs.cos * v["base_depth_mm"]
        layer = pairs.j * self._p_weights.size  # the layer of (slice, pressure 0)
        prob = np.zeros(self.counts.theta_deg.size)
        for k, wk in enumerate(self._p_weights):
            at = layer + k
            rows = (-lay.zr_min[at] - mz) / h - 0.5 + pad
            cols = mx / h - 0.5 - lay.col0[at] + pad
            # A read outside its own layer is 0 (as beyond the edge of a map of its own); the
            # outer two rows and columns of every layer are 0, so one inside interpolates as there.
            inside = (rows >= 0.0) & (rows <= blurred.shape[0] - 1) & (cols >= 0.0) & (cols <= lay.width[at] - 1)
            val = ndimage.map_coordinates(blurred, [np.where(inside, rows, -2.0), cols + lay.off[at]],
                                          order=1, mode="constant", cval=0.0)
            prob += np.bincount(pairs.config, weights=wk * pairs.weight * val, minlength=prob.size)
        return np.clip(prob, 0.0, 1.0)

    def _pairs(self, sa: float) -> _Pairs:
        """The (angle slice, configuration) pairs of angle noise σ_a with weight above 1e-12: the
        Gaussian mass of the noise in the slice. Kept until σ_a changes."""
        from scipy import special

        if self._pairs_cache is not None and self._pairs_cache.sigma == sa:
            return self._pairs_cache
        d, th = self.slice_deg, self.counts.theta_deg
        reach = 4.5 * sa + d  # beyond 4.5 σ a slice's weight is below 1e-5
        j_lo = int(math.floor((th.min() - reach) / d))
        j_hi = int(math.ceil((th.max() + reach) / d))
        centre = np.arange(j_lo, j_hi + 1) * d
        angles, which = np.unique(th, return_inverse=True)  # a sweep has a few angles
        if sa > 0:
            w = (special.ndtr((centre[:, None] + 0.5 * d - angles[None, :]) / sa)
                 - special.ndtr((centre[:, None] - 0.5 * d - angles[None, :]) / sa))
        else:
            w = (np.abs(angles[None, :] - centre[:, None]) <= 0.5 * d).astype(float)
        js, cs = np.nonzero((w > 1e-12)[:, which])  # slice-major: each configuration's sum runs in slice order
        t = np.radians(centre)
        self._pairs_cache = _Pairs(sa, j_lo, j_hi, js, cs, w[js, which[cs]], np.cos(t)[js], np.sin(t)[js],
                                   self.counts.x_mm[cs], self.counts.z_mm[cs])
        return self._pairs_cache

    def _layout(self, j_lo: int, j_hi: int, pad: int) -> _Layout:
        """The slices of angles j_lo..j_hi side by side, padded by `pad` (kept while they stay)."""
        lay = self._layout_cache
        if lay is not None and (lay.j_lo, lay.j_hi, lay.pad) == (j_lo, j_hi, pad):
            return lay
        slices = [self._slice(j, k) for j in range(j_lo, j_hi + 1) for k in range(self._p_weights.size)]
        width = np.array([s.geometry.shape[1] + 2 * pad for s in slices])
        off = np.concatenate([[0], np.cumsum(width)[:-1]])
        geometry = np.zeros((self.rows, int(width.sum())))
        log_energy = np.full(geometry.shape, -np.inf)
        for s, o in zip(slices, off):
            geometry[:, o + pad:o + pad + s.geometry.shape[1]] = s.geometry
            log_energy[:, o + pad:o + pad + s.geometry.shape[1]] = s.log_energy
        self._layout_cache = _Layout(j_lo, j_hi, pad, off.astype(float), width, np.array([s.zr_min for s in slices]),
                                     np.array([s.col0 for s in slices], dtype=float), geometry, log_energy)
        self._blur_key = None
        return self._layout_cache

    def _blurred(self, lay: _Layout, sp: float, compliance: float, e0: float) -> np.ndarray:
        """The layout's success maps for these σ_p, compliance and E0, blurred by the position
        noise, `pad` rows of zeros above and below (kept until one of the three changes: a step in
        the base offset, depth or angle noise, half of a finite-difference gradient's, reads the
        same maps). The paddings keep the layers apart: the blur reaches less than `pad` cells."""
        from scipy import ndimage, special

        key = (sp, compliance, e0)
        if self._blur_key != key:
            h = self.grid_mm
            # Rows deeper than the compliance are zero: left out (the padding stands for them).
            used = max(1, min(self.rows, int(math.ceil(compliance / h))))
            row_pass = np.clip((compliance - np.arange(used) * h) / h, 0.0, 1.0)
            log_e0 = math.log(e0) if e0 > 0 else -np.inf
            flip = special.ndtr((lay.log_energy[:used] - log_e0) / FLIP_LOG_SD)
            s_map = np.pad(lay.geometry[:used] * flip * row_pass[:, None], ((lay.pad, lay.pad), (0, 0)))
            if sp > 0:
                s_map = ndimage.gaussian_filter(s_map, sp / h, mode="constant", truncate=4.5)
            self._blur_key, self._blur_map = key, s_map
        return self._blur_map


# --- the fit ---------------------------------------------------------------------------------


def _to_fit_space(name: str, value: float) -> float:
    return math.log(value) if name in LOG_SCALE else value


def _from_fit_space(name: str, u: float) -> float:
    return math.exp(u) if name in LOG_SCALE else u


@dataclass(frozen=True)
class GoodnessOfFit:
    """Deviance and Pearson X² against the saturated binomial model, with p-values."""

    deviance: float
    pearson_x2: float
    n_configs: int
    df: int
    p_deviance_chi2: float
    p_deviance_bootstrap: float
    p_pearson_bootstrap: float
    n_boot: int

    def to_json(self) -> dict[str, Any]:
        return {"deviance": self.deviance, "pearson_x2": self.pearson_x2, "n_configs": self.n_configs,
                "df": self.df, "p_deviance_chi2": self.p_deviance_chi2,
                "p_deviance_bootstrap": self.p_deviance_bootstrap, "p_pearson_bootstrap": self.p_pearson_bootstrap,
                "n_boot": self.n_boot}


@dataclass(frozen=True)
class Calibration:
    """Fitted values, their 95 % intervals, the log-likelihood and the goodness of fit."""

    params: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    start: dict[str, float]
    log_likelihood: float
    log_likelihood_start: float
    gof: GoodnessOfFit
    n_trials: int
    n_configs: int
    ci_method: str
    converged: bool
    message: str
    at_bound: tuple[str, ...] = ()
    unidentified: tuple[str, ...] = ()
    ci_method_of: dict[str, str] = field(default_factory=dict)  # "wald" or "profile" per parameter
    unidentified_why: tuple[str, ...] = ()  # each unidentified parameter with the reason

    def to_json(self) -> dict[str, Any]:
        return {"params": self.params, "ci95": {k: list(v) for k, v in self.ci95.items()}, "start": self.start,
                "log_likelihood": self.log_likelihood, "log_likelihood_start": self.log_likelihood_start,
                "gof": self.gof.to_json(), "n_trials": self.n_trials, "n_configs": self.n_configs,
                "ci_method": self.ci_method, "converged": self.converged, "message": self.message,
                "at_bound": list(self.at_bound), "unidentified": list(self.unidentified),
                "unidentified_why": list(self.unidentified_why),
                "ci_method_of": dict(self.ci_method_of)}


def binomial_log_likelihood(p: np.ndarray, n: np.ndarray, k: np.ndarray) -> float:
    """Σ k ln p + (n − k) ln(1 − p), with p kept in [EPS, 1 − EPS] (binomial coefficients left out)."""
    p = np.clip(p, EPS, 1.0 - EPS)
    return float(np.sum(k * np.log(p) + (n - k) * np.log1p(-p)))


def deviance(p: np.ndarray, n: np.ndarray, k: np.ndarray) -> tuple[float, float]:
    """Deviance and Pearson X² of probabilities p against the saturated binomial model."""
    from scipy import special

    p = np.clip(p, EPS, 1.0 - EPS)
    dev = 2.0 * np.sum(special.xlogy(k, k / (n * p)) + special.xlogy(n - k, (n - k) / (n * (1.0 - p))), axis=-1)
    x2 = np.sum((k - n * p) ** 2 / (n * p * (1.0 - p)), axis=-1)
    return dev, x2


def goodness_of_fit(p: np.ndarray, counts: Counts, n_params: int, n_boot: int, seed: int) -> GoodnessOfFit:
    """Deviance / Pearson X² with a parametric bootstrap from the fitted probabilities.

    Most configurations of a sweep have five trials and a rate near 0, so the χ² approximation
    of the deviance does not hold (its p-value is given, but the bootstrap's is the one to read).
    The replicates are drawn from the fitted model and scored at the fitted values without a
    refit: refitting would lower each replicate's deviance by about the number of parameters (6)
    out of several hundred, so the bootstrap p-value is slightly conservative.
    """
    from scipy import stats

    n, k = counts.n, counts.k
    dev, x2 = deviance(p, n, k)
    rng = np.random.default_rng(seed)
    ks = rng.binomial(n.astype(np.int64)[None, :], np.clip(p, 0.0, 1.0)[None, :], size=(n_boot, n.size)).astype(float)
    dev_b, x2_b = deviance(p[None, :], n[None, :], ks)
    df = max(1, n.size - n_params)
    return GoodnessOfFit(float(dev), float(x2), int(n.size), int(df), float(stats.chi2.sf(dev, df)),
                         float((1 + np.sum(dev_b >= dev)) / (n_boot + 1)),
                         float((1 + np.sum(x2_b >= x2)) / (n_boot + 1)), int(n_boot))


# Where the Wald interval is not to be trusted the profile likelihood gives the interval: when the
# observed information is singular, the estimate is on its search bound, or the Wald half-width
# exceeds this (fit space: a factor e^1.5 ≈ 4.5 for the log-scale parameters, 3 mm for offsets).
_WALD_HALF_WIDTH = {True: 1.5, False: 3.0}
# A parameter is not identified by the run when its profile stays below the χ²₁ cut-off out to a
# search bound on either side (flat), or its interval spans more than a factor 100 (log scale) or
# more than 10 mm (offsets).
_IDENTIFIED_SPAN = {True: math.log(100.0), False: 10.0}
_CHI2_95 = 3.841458820694124  # χ²₁ 0.95 quantile: the profile likelihood's 95 % cut-off


def _profile_bound(nll, u_hat: np.ndarray, f_hat: float, i: int, direction: float, step: float,
                   lo: np.ndarray, hi: np.ndarray, hess: np.ndarray) -> tuple[float, bool]:
    """Where the profile deviance 2 (min over the others of nll − nll̂) of parameter i crosses the
    95 % cut-off going from û_i in `direction` (fit space); (that point, True) or (the search
    bound, False) if the profile stays below the cut-off up to it (a flat profile).

    Outward steps double from `step`. Where holding the others at the fit already stays below
    the cut-off the profile does too (it is the lower), and no re-fit is needed; elsewhere the
    others are re-fitted with L-BFGS-B, started where the observed information puts their
    optimum (−H_oo⁺ H_oi Δu_i from the fit). The crossing is found on the signed root deviance,
    which is linear in u_i where the profile is quadratic, narrowed by two false-position steps.
    """
    from scipy import optimize

    others = np.array([j for j in range(u_hat.size) if j != i])
    bound = hi[i] if direction > 0 else lo[i]
    slope = -np.linalg.pinv(hess[np.ix_(others, others)]) @ hess[others, i]
    slope = np.where(np.isfinite(slope), slope, 0.0)

    def deviance_at(t: float) -> float:
        def sub(v: np.ndarray) -> float:
            u = u_hat.copy()
            u[others], u[i] = v, t
            return nll(u)

        warm = np.clip(u_hat[others] + slope * (t - u_hat[i]), lo[others], hi[others])
        f_warm = sub(warm)
        res = optimize.minimize(sub, warm, method="L-BFGS-B", bounds=list(zip(lo[others], hi[others])),
                                options={"eps": 1e-5, "maxiter": 15})
        return 2.0 * (min(float(res.fun), f_warm) - f_hat)

    def held_at(t: float) -> float:
        u = u_hat.copy()
        u[i] = t
        return 2.0 * (nll(u) - f_hat)

    def root(d: float) -> float:
        return math.sqrt(max(d, 0.0))

    def crossing(t_in: float, r_in: float, t_out: float, r_out: float) -> float:
        """Linear in the root deviance between a point inside and one outside (bisection if flat)."""
        if not r_out - r_in > 1e-12:
            return 0.5 * (t_in + t_out)
        return t_in + min(max((cut - r_in) / (r_out - r_in), 0.0), 1.0) * (t_out - t_in)

    if held_at(bound) < _CHI2_95:
        return bound, False
    cut = math.sqrt(_CHI2_95)
    t_in, r_in, r_in_fitted = u_hat[i], 0.0, True
    for _ in range(8):
        t = float(np.clip(t_in + direction * step, lo[i], hi[i]))
        held = held_at(t)
        d = held if held < _CHI2_95 else deviance_at(t)
        if d >= _CHI2_95:
            t_out, r_out = t, root(d)
            if not r_in_fitted:
                r_in = root(deviance_at(t_in))
            for _ in range(2):
                t_mid = crossing(t_in, r_in, t_out, r_out)
                r_mid = root(deviance_at(t_mid))
                if r_mid >= cut:
                    t_out, r_out = t_mid, r_mid
                else:
                    t_in, r_in = t_mid, r_mid
            return crossing(t_in, r_in, t_out, r_out), True
        if t == bound:
            return bound, False
        # Held below the cut-off the profile's own value is lower still: re-fitted only if the
        # crossing turns out to lie beyond.
        t_in, r_in, r_in_fitted = t, root(d), held >= _CHI2_95
        step *= 2.0
    return t_in, False


def fit_calibration(lik: OutcomeLikelihood, start: dict[str, float], *, n_boot: int = 2000, seed: int = 0,
                    bounds: dict[str, tuple[float, float]] | None = None) -> Calibration:
    """Maximise the binomial likelihood of the run's counts over FITTED, from `start` (the profile's values).

    Intervals: Wald intervals from the observed information (the finite-difference Hessian of the
    log-likelihood) in the fit space (log scale for the positive parameters, so an interval never
    crosses 0) where they can be trusted; elsewhere (singular information, an estimate on its
    bound, a Wald interval wider than `_WALD_HALF_WIDTH`) the profile likelihood's, which re-fits
    the other five parameters along the way (`_profile_bound`). A parameter whose profile is flat
    out to a search bound, or whose interval spans orders of magnitude, is reported as not
    identified (`unidentified`), and the fit as not converged. Coverage is measured over planted
    runs (tests/benchmarks/bench_calibrate.py).
    """
    from scipy import optimize, stats

    counts = lik.counts
    bounds = bounds or default_bounds(start, lik)
    names = FITTED
    u0 = np.array([_to_fit_space(n, start[n]) for n in names])
    lo = np.array([_to_fit_space(n, bounds[n][0]) for n in names])
    hi = np.array([_to_fit_space(n, bounds[n][1]) for n in names])
    u0 = np.clip(u0, lo, hi)

    def values(u: np.ndarray) -> dict[str, float]:
        return {n: _from_fit_space(n, float(x)) for n, x in zip(names, u)}

    def nll(u: np.ndarray) -> float:
        return -binomial_log_likelihood(lik.probability(values(u)), counts.n, counts.k)

    ll_start = -nll(u0)
    u_best = _coarse_start(nll, u0, lo, hi, names)
    res = optimize.minimize(nll, u_best, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                            options={"eps": 1e-4, "maxiter": 200})
    u_hat = np.asarray(res.x, dtype=float)
    steps = np.array([0.2 if n not in LOG_SCALE else 0.03 for n in names])
    hess = _hessian(nll, u_hat, steps, lo, hi)
    ci: dict[str, tuple[float, float]] = {}
    method = "wald (observed information, log scale for positive parameters)"
    try:
        var = np.diag(np.linalg.inv(hess))
        if not np.all(np.isfinite(var)) or np.any(var <= 0):  # checked before the root: no warning
            raise np.linalg.LinAlgError("observed information not positive definite")
        se = np.sqrt(var)
    except np.linalg.LinAlgError:
        se = np.full(len(names), np.nan)
        method += ": not available, the observed information is singular at the fit"
    zq = float(stats.norm.ppf(0.975))
    # An estimate on its search bound has no two-sided Wald interval worth the name.
    at_bound = tuple(n for i, n in enumerate(names) if min(u_hat[i] - lo[i], hi[i] - u_hat[i]) < 1e-3)
    f_hat = float(res.fun)
    ci_of: dict[str, str] = {}
    unidentified: list[str] = []
    for i, n in enumerate(names):
        log_scale = n in LOG_SCALE
        wald_ok = np.isfinite(se[i]) and zq * se[i] <= _WALD_HALF_WIDTH[log_scale] and n not in at_bound
        if wald_ok:
            a, b = u_hat[i] - zq * se[i], u_hat[i] + zq * se[i]
            ci_of[n], crossed = "wald", (True, True)
        else:
            # The first step: the conditional standard error 1 / √H_ii (no larger than the profile's).
            step = float(se[i]) if np.isfinite(se[i]) and se[i] > 0 else (
                1.0 / math.sqrt(hess[i, i]) if hess[i, i] > 0 else (0.25 if log_scale else 1.0))
            step = min(step, 0.25 * (hi[i] - lo[i]))
            (a, lo_ok), (b, hi_ok) = (_profile_bound(nll, u_hat, f_hat, i, d, step, lo, hi, hess) for d in (-1.0, 1.0))
            ci_of[n], crossed = "profile", (lo_ok, hi_ok)
        if not all(crossed):
            unidentified.append(f"{n} (profile flat to the {'lower' if not crossed[0] else 'upper'} search bound)")
        elif b - a > _IDENTIFIED_SPAN[log_scale]:
            unidentified.append(f"{n} (interval {_from_fit_space(n, a):.3g} to {_from_fit_space(n, b):.3g})")
        ci[n] = (_from_fit_space(n, a), _from_fit_space(n, b))
    if any(v == "profile" for v in ci_of.values()):
        method += "; profile likelihood (χ²₁ cut-off) for " + ", ".join(n for n in names if ci_of[n] == "profile")
    p_hat = lik.probability(values(u_hat))
    gof = goodness_of_fit(p_hat, counts, len(names), n_boot, seed)
    message = str(res.message)
    if at_bound:
        message += f"; on the search bound: {', '.join(at_bound)} (its interval is not reliable)"
    if unidentified:
        message += f"; not identified by this run: {', '.join(unidentified)}"
    ok = bool(res.success) and not at_bound and not unidentified
    return Calibration(values(u_hat), ci, dict(start), -f_hat, ll_start, gof, counts.n_trials,
                       int(counts.n.size), method, ok, message, at_bound,
                       tuple(u.split(" ")[0] for u in unidentified), ci_of, tuple(unidentified))


def default_bounds(start: dict[str, float], lik: OutcomeLikelihood) -> dict[str, tuple[float, float]]:
    """Search bounds: the offsets within 15 mm of the profile's, the rest over a decade and more."""
    b: dict[str, tuple[float, float]] = {}
    for n in ("base_offset_mm", "base_depth_mm"):
        b[n] = (max(0.0, start[n] - 15.0), start[n] + 15.0)
    b["compliance_mm"] = (0.1, lik.compliance_max_mm)
    b["flip_energy_n_mm"] = (1e-3, max(50.0, 10 * start["flip_energy_n_mm"]))
    b["position_noise_mm"] = (0.05, max(4.0, 2 * start["position_noise_mm"]))
    b["angle_noise_deg"] = (0.02, max(2.0, 2 * start["angle_noise_deg"]))
    return b


def _coarse_start(nll, u0: np.ndarray, lo: np.ndarray, hi: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """The best base offset / depth on a 2 mm lattice within 8 mm of the start (the others held).

    A profile's guess can put the modelled band millimetres away from the run's, where the
    likelihood is flat (no success predicted anywhere near the observed ones) and a local
    optimiser cannot tell which way to go.
    """
    i_o, i_d = names.index("base_offset_mm"), names.index("base_depth_mm")
    best, best_u = nll(u0), u0.copy()
    span = np.arange(-8.0, 8.01, 2.0)
    for do in span:
        for dd in span:
            u = u0.copy()
            u[i_o] = np.clip(u0[i_o] + do, lo[i_o], hi[i_o])
            u[i_d] = np.clip(u0[i_d] + dd, lo[i_d], hi[i_d])
            f = nll(u)
            if f < best:
                best, best_u = f, u
    return best_u


def _hessian(f, u: np.ndarray, h: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Central-difference Hessian of f at u with steps h (shifted inside the bounds)."""
    d = u.size
    centre = np.clip(u, lo + h, hi - h)
    f0 = f(centre)
    hess = np.zeros((d, d))
    for i in range(d):
        e_i = np.zeros(d)
        e_i[i] = h[i]
        hess[i, i] = (f(centre + e_i) - 2 * f0 + f(centre - e_i)) / h[i] ** 2
        for j in range(i):
            e_j = np.zeros(d)
            e_j[j] = h[j]
            hess[i, j] = hess[j, i] = (f(centre + e_i + e_j) - f(centre + e_i - e_j) - f(centre - e_i + e_j)
                                       + f(centre - e_i - e_j)) / (4 * h[i] * h[j])
    return hess


# --- a run and a profile in, a calibrated profile out ---------------------------------------

# The strip and the pressure a run was made with must be the profile's: the model's energy and
# tip path depend on them, and a profile calibrated on another strip would be wrong for its own.
_RUN_MUST_MATCH = (("strip", "length_mm"), ("strip", "width_mm"), ("strip", "gsm"), ("regulators", "p2_mpa"))


def run_counts(run_dir: Any, config_profile: Any) -> tuple[Counts, dict[str, Any]]:
    """The run's per-configuration counts and manifest, after checking it can calibrate this profile."""
    from pathlib import Path

    from flexflip_cli.analysis.load import counted_trials, load_trials, read_manifest
    from flexflip_cli.analysis.provenance import source_of_manifest
    from flexflip_cli.errors import InputError

    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise InputError(f"{run_dir} does not exist")
    if not run_dir.is_dir() or not (run_dir / "trials.sqlite").is_file():
        raise InputError(f"{run_dir} is not a run directory (no trials.sqlite)")
    manifest = read_manifest(run_dir)
    source = source_of_manifest(manifest)
    if source == "mock surrogate":
        raise InputError(f"{run_dir}: its outcomes come from the mock surrogate, not a rig or the mechanics "
                         "model; there is nothing to calibrate the mechanics model to")
    run_profile = manifest.get("profile") if isinstance(manifest.get("profile"), dict) else {}
    for table, key in _RUN_MUST_MATCH:
        run_value = (run_profile.get(table) or {}).get(key) if isinstance(run_profile.get(table), dict) else None
        ours = config_profile.section(table)[key]
        if isinstance(run_value, (int, float)) and not math.isclose(float(run_value), float(ours), rel_tol=1e-9):
            raise InputError(f"{run_dir} was made with {table}.{key} = {run_value:g}, the profile has {ours:g}; "
                             "calibrate with a profile of the run's strip and pressures")
    df = counted_trials(load_trials(run_dir))
    if df.empty:
        raise InputError(f"{run_dir} has no success / failure trials to calibrate to")
    return count_configs(df), manifest


def calibrate(run_dir: Any, profile: Any, *, n_boot: int = 2000, seed: int = 0) -> Calibration:
    """Fit FITTED of `profile` (a loaded Profile with [hand] and [mechanics]) to the run's trials."""
    from flexflip_cli.errors import InputError
    from flexflip_cli.profile import mechanics_config

    if not profile.section("hand") or not profile.section("mechanics"):
        raise InputError(f"{profile.source} has no [hand] and [mechanics] tables: the mechanics model has "
                         "nothing to calibrate (see flexflip_cli/mechanics/example_profile_tables.toml)")
    config = mechanics_config(profile)
    counts, _ = run_counts(run_dir, profile)
    lik = OutcomeLikelihood(config, counts, compliance_max_mm=max(12.0, 2 * config.compliance_mm))
    start = {name: float(getattr(config, name)) for name in FITTED}
    bounds = default_bounds(start, lik)
    for name, (lo, hi) in bounds.items():
        if not lo <= start[name] <= hi:
            raise InputError(f"{TABLE[name]}.{name} = {start[name]:g} in {profile.source} is outside what the fit "
                             f"searches ({lo:g} to {hi:g})")
    return fit_calibration(lik, start, n_boot=n_boot, seed=seed, bounds=bounds)


def _toml_value(value: Any) -> str:
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, float):
        if not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return str(value)


def calibrated_profile_text(text: str, cal: Calibration, run_label: str, date: str) -> str:
    """A copy of a profile's TOML with the fitted values in place, each marked `calibrated from RUN`,
    and a [calibration] table (run, date, log-likelihood, goodness of fit, 95 % intervals).

    ValueError if a fitted key is not a plain `key = value` line of its table (then nothing is written).
    """
    import re

    lines = text.splitlines()
    table = None
    done: set[str] = set()
    header = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-]+)\s*\]\s*(#.*)?$")
    out: list[str] = []
    for line in lines:
        m = header.match(line)
        if m:
            table = m.group(1)
            if table == "calibration":
                raise ValueError("the profile already has a [calibration] table; start from an uncalibrated copy")
        else:
            key = re.match(r"^(\s*)([A-Za-z0-9_]+)(\s*=\s*)", line)
            if key and key.group(2) in TABLE and TABLE[key.group(2)] == table:
                name = key.group(2)
                lo, hi = cal.ci95[name]
                value = f"{cal.params[name]:.4g}"
                comment = f"# calibrated from {run_label} (95 % CI {lo:.4g} to {hi:.4g}; was {cal.start[name]:g})"
                line = f"{key.group(1)}{name}{key.group(3)}{value}"
                line = f"{line:<30}{comment}" if len(line) < 30 else f"{line}  {comment}"
                done.add(name)
        out.append(line)
    missing = [n for n in FITTED if n not in done]
    if missing:
        raise ValueError(f"[{TABLE[missing[0]]}] {missing[0]} is not a plain `key = value` line of the profile; "
                         "cannot write a calibrated copy")
    g = cal.gof
    out += ["", "# Written by `flexflip calibrate-model`: maximum likelihood of the mechanics outcome model",
            "# (flexflip_cli/mechanics/calibrate.py) over the run's success / failure trials.",
            "[calibration]",
            f"run = {_toml_value(run_label)}",
            f"date = {_toml_value(date)}",
            f"n_trials = {cal.n_trials}",
            f"n_configs = {cal.n_configs}",
            f"log_likelihood = {_toml_value(round(cal.log_likelihood, 4))}",
            f"deviance = {_toml_value(round(g.deviance, 4))}",
            f"p_deviance_bootstrap = {_toml_value(round(g.p_deviance_bootstrap, 4))}",
            f"ci_method = {_toml_value(cal.ci_method)}"]
    for name in FITTED:
        lo, hi = cal.ci95[name]
        out.append(f"ci95_{name} = {_toml_value([float(f'{lo:.4g}'), float(f'{hi:.4g}')])}")
    return "\n".join(out) + "\n"
