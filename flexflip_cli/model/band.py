"""The band model and its posterior, as weighted particles (Laplace + importance sampling).

The one band model of flexflip: the adaptive design chooses trials with it and `flexflip fit
--method band` reports its law, intervals and x interval, so both give one answer. The model:

    P(success | x, z, θ) = γ + (peak(x) − γ) · exp(−½ |(θ − a (z − z_mid) − c) / w(x)|^κ)

with γ = ½ · expit(h) a chance-success floor in [0, ½), logit(peak) and log w functions of x —
by the x-shape: `smooth` (the default), polynomials of degree ≤ 2 in u = (x − x_mid) / x_half
(x_mid, x_half: the grid's centre and half range); `free`, one value per grid x — so
peak < 1 leaves room for lapses. c is θ̂ at mid-z (deg), a the slope (deg/mm). κ = 2 e^η is the
band's shape across θ, one for the rig: 2 a Gaussian band, larger a flat top with steep edges.

Why a shape at all: the x interval counts the cells whose P reaches the threshold, the band's
width at that level, and a Gaussian fitted to a flat-topped band (the mechanics dry run's, a third
of the benchmark's random bands) gets that width wrong by a few cells wherever the trials sit. With
κ the design's reading of the mechanics rig agreed with the full grid's in 90 % of seeds instead
of 70 % (measured with the rule on the rates, before the `grid` x rule), and it settles the
surrogate and the planted band in fewer trials (the benchmark).

Why smooth in x by default and not free per x: the x interval is the threshold
rule on predicted feasible cells, and each x's count hangs on where its peak crosses the
threshold. Free per x, that count follows each x's own noise, and two full grids of the same rig
give different intervals (the benchmark measured 20–35 % agreement on the planted band and the
mechanics dry run, against 95 % with the quadratic); smoothed over x it is reproducible.

Parameters β = [a, c, h, peak coefficients…, log-width coefficients…, η]. The prior is Gaussian and
weak, scaled to the grid (the band's centre anywhere in, or a little beyond, the tested θ range;
slopes up to a few times θ span / z span). The posterior is approximated by a Laplace fit at the
maximum a-posteriori point whose covariance seeds a multivariate-t proposal; importance weights
(exact posterior / proposal) correct it, so a skewed or bounded posterior is still sampled
honestly. Everything is vectorised over particles × configurations.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, special, stats

X_SHAPES = ("auto", "smooth", "free", "pooled")
# `pooled`: the quadratic plus each x's own departure from it, N(0, sd) in logit(peak) and log w:
# a peak or width that no quadratic follows (a plateau, a cliff) is followed where its trials say
# so, while an x with few trials stays near the quadratic of its neighbours.
POOLED_SD = (0.8, 0.3)
VARIANTS = ("auto", "plain", "asymmetric", "curved")
# `auto` takes the asymmetric or the curved band only where the trials reject the plain one
# (a likelihood-ratio test, 1 df) at this level.
VARIANT_LEVEL = 0.01
# `auto` takes `free` only where the trials reject `smooth` (likelihood ratio at the optima) at this level.
X_SHAPE_LEVEL = 0.01
_P_EPS = 1e-9
_PMC_ROUNDS = 4
_ETA_CAP = 2.0  # the band's shape κ = 2 e^η kept within 0.27–15 (a spike to a box)


@dataclass(frozen=True)
class Frame:
    """The coordinates the parameters live in, fixed by the candidate grid (mm, deg)."""

    x_mid_mm: float
    x_half_mm: float
    z_mid_mm: float
    theta_lo_deg: float
    theta_hi_deg: float
    z_span_mm: float
    degree: int
    # `smooth`: logit(peak) and log w polynomials of `degree` in u; `free`: one value per grid x;
    # `auto`: smooth, unless the trials reject it for free (fit_posterior).
    x_shape: str = "smooth"
    grid_x_mm: tuple[float, ...] = ()
    # The band's variant across θ (SHAPES): `plain` (one half-width), `asymmetric` (a half-width on
    # each side of the centre line, log ratio σ: w·e^{+σ/2} above, w·e^{−σ/2} below) or `curved`
    # (a centre line with a quadratic term ρ·(z − z_mid)²). Their parameters sit before η.
    variant: str = "plain"
    z_values_mm: tuple[float, ...] = ()

    @classmethod
    def from_axes(cls, xs: np.ndarray, zs: np.ndarray, thetas: np.ndarray, x_shape: str = "smooth",
                  variant: str = "plain") -> Frame:
        if x_shape not in X_SHAPES:
            raise ValueError(f"unknown x-shape {x_shape!r}")
        if variant not in VARIANTS:
            raise ValueError(f"unknown band variant {variant!r}")
        xs, zs, thetas = (np.asarray(v, float) for v in (xs, zs, thetas))
        return cls(
            x_mid_mm=float(0.5 * (xs.min() + xs.max())),
            x_half_mm=float(max(0.5 * np.ptp(xs), 1.0)),
            z_mid_mm=float(0.5 * (zs.min() + zs.max())),
            theta_lo_deg=float(thetas.min()),
            theta_hi_deg=float(thetas.max()),
            z_span_mm=float(max(np.ptp(zs), 1e-9)),
            degree=int(min(2, np.unique(xs).size - 1)),
            x_shape=x_shape,
            grid_x_mm=tuple(float(v) for v in np.unique(xs)),
            variant=variant,
            z_values_mm=tuple(float(v) for v in np.unique(zs)),
        )

    @property
    def d(self) -> int:
        """Coefficients of logit(peak) and of log w each."""
        if self.x_shape == "free":
            return len(self.grid_x_mm)
        if self.x_shape == "pooled":
            return self.degree + 1 + len(self.grid_x_mm)
        return self.degree + 1  # smooth, and auto until chosen

    @property
    def n_extra(self) -> int:
        return 0 if self.variant == "plain" else 1

    @property
    def extra_index(self) -> int:
        """Index of the variant's parameter (σ or ρ), just before η."""
        return 3 + 2 * self.d

    @property
    def n_params(self) -> int:
        return 4 + 2 * self.d + self.n_extra

    def powers(self, x_mm: np.ndarray) -> np.ndarray:
        """(n, d) basis rows at x: powers of u = (x − x_mid)/x_half (`smooth`), or the indicator
        of the nearest grid x (`free`)."""
        x = np.atleast_1d(np.asarray(x_mm, float))
        grid = np.asarray(self.grid_x_mm)
        onehot = np.zeros((x.size, grid.size))
        onehot[np.arange(x.size), np.abs(x[:, None] - grid[None, :]).argmin(axis=1)] = 1.0
        if self.x_shape == "free":
            return onehot
        u = (x - self.x_mid_mm) / self.x_half_mm
        powers = u[:, None] ** np.arange(self.degree + 1)[None, :]
        return np.hstack([powers, onehot]) if self.x_shape == "pooled" else powers

    def constant(self, value: float) -> np.ndarray:
        """Basis coefficients that give `value` at every x."""
        out = np.zeros(self.d)
        if self.x_shape == "free":
            out[:] = value
        else:
            out[0] = value
        return out

    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation of the independent Gaussian prior on β."""
        span = max(self.theta_hi_deg - self.theta_lo_deg, 1.0)
        d = self.d
        mean = np.zeros(self.n_params)
        sd = np.zeros(self.n_params)
        mean[0], sd[0] = 0.0, max(2.0 * span / self.z_span_mm, 0.5)
        mean[1], sd[1] = 0.5 * (self.theta_lo_deg + self.theta_hi_deg), span
        mean[2], sd[2] = special.logit(0.08), 1.5          # floor γ ≈ 0.02 a priori, up to ~0.3
        # peak ≈ 0.8, anywhere in (0.05, 0.99); width about a sixth of the θ span (0.45–5×)
        mean[3:3 + d], sd[3:3 + d] = self.constant(1.5), 1.5
        mean[3 + d:3 + 2 * d], sd[3 + d:3 + 2 * d] = self.constant(math.log(max(span / 6.0, 0.25))), 0.8
        if self.x_shape == "pooled":  # each x's own departure from the quadratic, pooled toward it
            q = self.degree + 1
            sd[3 + q:3 + d], sd[3 + d + q:3 + 2 * d] = POOLED_SD
        mean[-1], sd[-1] = 0.0, 0.35                       # shape κ = 2 e^η: Gaussian (2) a priori, ~1–4
        if self.variant == "asymmetric":
            sd[self.extra_index] = 0.7                     # one side up to ~4× the other's width
        elif self.variant == "curved":
            sd[self.extra_index] = 4.0 * span / self.z_span_mm ** 2  # a bend of a few θ spans over the z range
        return mean, sd

    def centre_offset(self, beta: np.ndarray) -> np.ndarray:
        """(m,) what moves the band's centre (the midpoint of its half-peak edges) off the
        parameter line at mid-z (deg): for `asymmetric`, half the difference of the two half-peak
        half-widths at the x of the highest peak; for `curved`, the mean of ρ·(z − z_mid)² over the
        grid's z (the least-squares line through the curved centre over the z range has the
        same slope); 0 for `plain`."""
        beta = np.atleast_2d(beta)
        if self.variant == "plain":
            return np.zeros(beta.shape[0])
        extra = beta[:, self.extra_index]
        if self.variant == "curved":
            zc = np.asarray(self.z_values_mm) - self.z_mid_mm
            return extra * float(np.mean(zc * zc))
        d = self.d
        basis = self.powers(np.asarray(self.grid_x_mm))
        best = np.argmax(beta[:, 3:3 + d] @ basis.T, axis=1)
        log_w = np.take_along_axis(beta[:, 3 + d:3 + 2 * d] @ basis.T, best[:, None], axis=1)[:, 0]
        kappa = 2.0 * np.exp(np.clip(beta[:, -1], -_ETA_CAP, _ETA_CAP))
        return np.exp(log_w) * np.sinh(0.5 * extra) * (2.0 * math.log(2.0)) ** (1.0 / kappa)


@dataclass(frozen=True)
class Observations:
    """Counted trials aggregated per configuration (mm, deg, counts)."""

    x_mm: np.ndarray
    z_mm: np.ndarray
    theta_deg: np.ndarray
    n: np.ndarray
    k: np.ndarray

    @classmethod
    def from_trials(cls, x_mm, z_mm, theta_deg, success) -> Observations:
        """Aggregate one row per trial (success 1/0) into per-configuration counts."""
        cfg = np.column_stack([np.asarray(v, float) for v in (x_mm, z_mm, theta_deg)]).reshape(-1, 3)
        s = np.asarray(success, float).reshape(-1)
        if cfg.shape[0] == 0:
            empty = np.zeros(0)
            return cls(empty, empty, empty, empty, empty)
        uniq, inverse = np.unique(cfg, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        n = np.bincount(inverse, minlength=len(uniq)).astype(float)
        k = np.bincount(inverse, weights=s, minlength=len(uniq))
        return cls(uniq[:, 0], uniq[:, 1], uniq[:, 2], n, k)

    @property
    def n_trials(self) -> int:
        return int(self.n.sum())


def probability(beta: np.ndarray, frame: Frame, powers: np.ndarray, zc: np.ndarray, theta: np.ndarray,
                dtype: type = np.float64) -> np.ndarray:
    """P(success) for parameter rows β (m, p) at configurations (n,): an (m, n) array of dtype."""
    beta = np.atleast_2d(beta).astype(dtype, copy=False)
    zc, theta = np.asarray(zc, dtype), np.asarray(theta, dtype)
    d = frame.d
    # peak(x) and w(x) only vary with x, of which a grid has a handful: evaluate them once per x
    # and fill the output x by x (configurations of one x are usually contiguous: grid order).
    pw, inverse = _x_rows(powers)
    pw = pw.astype(dtype)
    ux = pw[:, 0]
    floor = 0.5 * special.expit(beta[:, 2:3])
    amp = special.expit(beta[:, 3:3 + d] @ pw.T) - floor
    out = np.empty((beta.shape[0], zc.size), dtype=dtype)
    contiguous = bool(np.all(np.diff(inverse) >= 0))
    # A far-off residual of a narrow band squares to ∞ (P = floor there, as it should); a width
    # below 1e-12 deg is a spike whatever its value, and the cap keeps 0 · ∞ out of the residuals.
    with np.errstate(over="ignore"):
        inv_w = np.minimum(np.exp(-(beta[:, 3 + d:3 + 2 * d] @ pw.T)), 1e12)
        half_kappa = np.exp(np.clip(beta[:, -1:], -_ETA_CAP, _ETA_CAP))
        extra = beta[:, frame.extra_index:frame.extra_index + 1] if frame.n_extra else None
        _fill(out, beta, zc, theta, inverse, ux.size, contiguous, inv_w, amp, floor, half_kappa,
              frame.variant, extra)
    return out


def _x_rows(powers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct basis rows (one per x), ordered by x, and each configuration's index into them."""
    if powers.shape[1] > 1 and np.all(powers[:, 0] == 1.0):  # smooth: u, the linear term, orders them
        key = powers[:, 1]
    else:  # free (one indicator per row) or a single x
        key = powers.argmax(axis=1).astype(float)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return powers[first], inverse.reshape(-1)


def _fill(out, beta, zc, theta, inverse, n_x, contiguous, inv_w, amp, floor, half_kappa,
          variant: str = "plain", extra: np.ndarray | None = None) -> None:
    """The band term x by x into out (see probability)."""
    if extra is not None and variant == "asymmetric":
        above, below = np.exp(-0.5 * extra), np.exp(0.5 * extra)  # 1/w's factor on each side
    for j in range(n_x):
        cols = slice(int(np.searchsorted(inverse, j)), int(np.searchsorted(inverse, j, side="right"))) \
            if contiguous else np.flatnonzero(inverse == j)
        r = np.multiply(beta[:, 0:1], -zc[None, cols])
        r += theta[None, cols]
        r -= beta[:, 1:2]
        if extra is not None and variant == "curved":
            r -= extra * np.square(zc[None, cols])
        r *= inv_w[:, j:j + 1]
        if extra is not None and variant == "asymmetric":
            r *= np.where(r > 0, above, below)
        np.square(r, out=r)
        np.power(r, half_kappa, out=r)
        r *= -0.5
        np.exp(r, out=r)
        r *= amp[:, j:j + 1]
        r += floor
        out[:, cols] = r


class _Objective:
    """Negative log posterior of β and its gradient, on aggregated counts."""

    def __init__(self, frame: Frame, obs: Observations) -> None:
        self.frame = frame
        self.powers = frame.powers(obs.x_mm)
        self.zc = obs.z_mm - frame.z_mid_mm
        self.theta = obs.theta_deg
        self.n, self.k = obs.n, obs.k
        self.prior_mean, self.prior_sd = frame.prior()

    def parts(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P per configuration and ∂P/∂β (n_configs × n_params)."""
        d = self.frame.d
        a, c, h = beta[0], beta[1], beta[2]
        g = special.expit(self.powers @ beta[3:3 + d])
        # Capped as in probability(): on its way the optimiser may narrow an x's band to nothing
        # (a band that vanishes faster than the quadratic follows), which must not overflow into 0 · ∞.
        inv_w2 = np.exp(np.minimum(-2.0 * (self.powers @ beta[3 + d:3 + 2 * d]), 2.0 * math.log(1e12)))
        hk = math.exp(min(max(beta[-1], -_ETA_CAP), _ETA_CAP))  # κ / 2
        s = special.expit(h)
        floor = 0.5 * s
        variant, ei = self.frame.variant, self.frame.extra_index
        r = self.theta - a * self.zc - c
        if variant == "curved":
            r = r - beta[ei] * self.zc * self.zc
        side = None
        if variant == "asymmetric":
            side = np.where(r > 0, 1.0, -1.0)
            inv_w2 = inv_w2 * np.exp(-side * beta[ei])
        q = np.minimum(r * r * inv_w2, 1e4)
        positive = q > 0
        log_q = np.log(np.where(positive, q, 1.0))
        qk = np.where(positive, np.exp(np.minimum(hk * log_q, math.log(1e4))), 0.0)  # (r / w)^κ
        e = np.exp(-0.5 * qk)
        p = floor + (g - floor) * e
        amp = (g - floor) * e
        slope_q = np.where(positive, hk * qk / np.where(positive, q, 1.0), 0.0)  # d(q^hk)/dq
        jac = np.empty((p.size, self.frame.n_params))
        np.multiply(amp * r * slope_q, inv_w2, out=jac[:, 1])
        np.multiply(jac[:, 1], self.zc, out=jac[:, 0])
        np.multiply(1.0 - e, 0.5 * s * (1.0 - s), out=jac[:, 2])
        np.multiply((e * g * (1.0 - g))[:, None], self.powers, out=jac[:, 3:3 + d])
        np.multiply((amp * hk * qk)[:, None], self.powers, out=jac[:, 3 + d:3 + 2 * d])
        jac[:, -1] = -0.5 * amp * hk * qk * log_q
        if variant == "curved":
            jac[:, ei] = jac[:, 1] * self.zc * self.zc
        elif variant == "asymmetric":
            jac[:, ei] = 0.5 * side * amp * hk * qk
        return p, jac

    def prior_term(self, beta: np.ndarray) -> float:
        """The negative log prior (up to a constant): the objective less the likelihood's part."""
        z = (beta - self.prior_mean) / self.prior_sd
        return 0.5 * float(z @ z)

    def __call__(self, beta: np.ndarray) -> tuple[float, np.ndarray]:
        z = (beta - self.prior_mean) / self.prior_sd
        value = 0.5 * float(z @ z)
        grad = z / self.prior_sd
        if self.n.size:
            p, jac = self.parts(beta)
            p = np.clip(p, _P_EPS, 1.0 - _P_EPS)
            value -= float(np.sum(self.k * np.log(p) + (self.n - self.k) * np.log1p(-p)))
            grad = grad + jac.T @ (-(self.k / p - (self.n - self.k) / (1.0 - p)))
        return value, grad

    def precision(self, beta: np.ndarray) -> np.ndarray:
        """Expected (Fisher) information of the likelihood plus the prior's precision."""
        out = np.diag(1.0 / self.prior_sd ** 2)
        if self.n.size:
            p, jac = self.parts(beta)
            p = np.clip(p, 1e-6, 1.0 - 1e-6)
            out = out + jac.T @ (jac * (self.n / (p * (1.0 - p)))[:, None])
        return out

    def log_posterior(self, betas: np.ndarray) -> np.ndarray:
        """Unnormalised log posterior of many β rows at once (m,)."""
        z = (betas - self.prior_mean) / self.prior_sd
        out = -0.5 * np.sum(z * z, axis=1)
        if self.n.size:
            # Single precision: the weights need log-likelihood differences to ~1e-3 nats, not 1e-12.
            p = probability(betas, self.frame, self.powers, self.zc, self.theta, np.float32)
            np.clip(p, 1e-7, 1.0 - 1e-7, out=p)
            k, f = self.k.astype(np.float32), (self.n - self.k).astype(np.float32)
            out = out + (np.log(p) @ k).astype(float) + (np.log1p(-p) @ f).astype(float)
        return out


def _starts(obj: _Objective) -> list[np.ndarray]:
    """The prior mean, and lines through the successes (weighted least squares of θ on z)."""
    starts = [obj.prior_mean.copy()]
    if obj.n.size and obj.k.sum() > 0 and np.ptp(obj.zc[obj.k > 0]) > 0:
        w = obj.k / obj.n
        a, c = np.polynomial.polynomial.polyfit(obj.zc, obj.theta, 1, w=np.sqrt(w * obj.n))[::-1]
        resid = obj.theta - a * obj.zc - c
        sd = math.sqrt(max(float(np.average(resid ** 2, weights=w * obj.n)), 0.25))
        for width in (sd, 0.5 * sd):
            beta = obj.prior_mean.copy()
            beta[0], beta[1] = a, c
            d = obj.frame.d
            beta[3:3 + d] = obj.frame.constant(special.logit(min(max(float(w.max()), 0.1), 0.95)))
            beta[3 + d:3 + 2 * d] = obj.frame.constant(math.log(width))
            starts.append(beta)
    return starts


@dataclass(frozen=True)
class Particles:
    """Weighted draws of β (m, p) from the posterior; weights sum to 1."""

    frame: Frame
    beta: np.ndarray
    weight: np.ndarray
    map_beta: np.ndarray
    ess: float
    # With x-shape `auto`: the likelihood-ratio test of smooth against free (statistic, df, p).
    x_shape_test: tuple[float, int, float] | None = None
    # With variant `auto`: each variant's likelihood-ratio test against the plain band (statistic, p).
    variant_test: dict[str, tuple[float, float]] | None = None

    def trimmed(self, mass: float = 0.999) -> Particles:
        """The heaviest particles that carry `mass` of the weight, renormalised: the rest change
        no expectation by more than 1 − mass, and the design's arrays shrink with them."""
        order = np.argsort(-self.weight, kind="stable")
        keep = order[: int(np.searchsorted(np.cumsum(self.weight[order]), mass)) + 1]
        keep = np.sort(keep)
        w = self.weight[keep]
        return Particles(self.frame, self.beta[keep], w / w.sum(), self.map_beta, self.ess, self.x_shape_test,
                         self.variant_test)

    def probability(self, x_mm: np.ndarray, z_mm: np.ndarray, theta_deg: np.ndarray,
                    dtype: type = np.float32) -> np.ndarray:
        """(m, n) success probabilities of every particle at configurations (mm, deg).

        Single precision by default: the design needs many of them fast, not 15 digits.
        """
        return probability(self.beta, self.frame, self.frame.powers(x_mm),
                           np.asarray(z_mm, float) - self.frame.z_mid_mm, np.asarray(theta_deg, float), dtype)


def _local_optima(obj: _Objective, rng: np.random.Generator, n_random: int) -> list[optimize.OptimizeResult]:
    """Minima of the negative log posterior from fixed and seeded random starts, best first.

    The band's x-shape (peak and width polynomials) can fit nearly as well in two ways that pull
    the centre line apart; a single Laplace fit would then report one of them with false
    confidence, so every distinct optimum joins the proposal.
    """
    starts = _starts(obj)
    base = starts[-1] if len(starts) > 1 else obj.prior_mean
    for _ in range(n_random):
        beta = base.copy()
        beta[3:] = obj.prior_mean[3:] + 0.7 * obj.prior_sd[3:] * rng.standard_normal(beta.size - 3)
        beta[0] += 0.1 * obj.prior_sd[0] * rng.standard_normal()
        starts.append(beta)
    results = [_minimise(obj, st) for st in starts]
    return sorted(results, key=lambda r: r.fun)


def _minimise(obj: _Objective, start: np.ndarray, rounds: int = 4) -> optimize.OptimizeResult:
    """BFGS on the parameters scaled by the square root of their information at the start
    (Jacobi preconditioning), restarted from where it stopped when its line search fails.

    Unscaled, the parameters' curvatures differ by orders of magnitude once there are thousands
    of trials (the slope per mm against a width's log): BFGS then stops on a line-search failure
    far from any optimum, and which start happened to get furthest decided the answer.
    """
    x = np.asarray(start, float)
    res = None
    for _ in range(rounds):
        diag = np.diag(obj.precision(x))
        scale = np.sqrt(np.where(np.isfinite(diag) & (diag > 0), diag, 1.0))

        def scaled(v: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = obj(v / scale)
            return value, grad / scale

        r = optimize.minimize(scaled, x * scale, jac=True, method="BFGS", options={"gtol": 1e-5, "maxiter": 500})
        moved = res is None or r.fun < res.fun - 1e-9
        x = r.x / scale
        r.x, r.jac = x, np.asarray(r.jac) * scale
        if res is None or r.fun <= res.fun:
            res = r
        if r.success or not moved:
            break
    assert res is not None
    return res


def fit_posterior(frame: Frame, obs: Observations, rng: np.random.Generator, n_particles: int = 2000,
                  n_random_starts: int = 2) -> Particles:
    """The posterior as importance-weighted draws from a mixture of t proposals, one around the
    Laplace fit of each distinct local optimum within 10 nats of the best.

    With x-shape `auto` the smooth and the free x-shape are both fitted; where a likelihood-ratio
    test at their optima rejects the smooth one at X_SHAPE_LEVEL, the free one is taken if the
    Laplace approximation of the evidence favours it too, else the pooled one if it favours that:
    the smooth shape carries sparse runs (an x with few trials borrows from its neighbours), the
    free one a full grid whose peak and width follow no quadratic (whose centre line a wrong
    x-shape would bias), the pooled one the runs between.
    """
    test = variant_test = None
    wanted = frame.variant
    if wanted == "auto":
        frame = dataclasses.replace(frame, variant="plain")
    if frame.x_shape == "auto":
        frame, obj, optima, test = _choose_x_shape(frame, obs, rng, n_random_starts)
    else:
        obj = _Objective(frame, obs)
        optima = _local_optima(obj, rng, n_random_starts)
    if wanted == "auto" and obs.n.size:
        frame, obj, optima, variant_test = _choose_variant(frame, obj, optima, obs)
    modes: list[tuple[np.ndarray, np.ndarray, float]] = []
    for res in optima:
        if res.fun > optima[0].fun + 10.0:
            break
        cov = np.linalg.inv(obj.precision(res.x))
        cov = 0.5 * (cov + cov.T)
        prec0 = np.linalg.inv(modes[0][1]) if modes else None
        if prec0 is not None and any(float((res.x - m) @ prec0 @ (res.x - m)) < 1.0 for m, _, _ in modes):
            continue
        modes.append((res.x, cov, float(res.fun)))
    logit_share = np.array([-f + 0.5 * np.linalg.slogdet(c)[1] for _, c, f in modes])
    share = np.exp(logit_share - logit_share.max())
    share = np.maximum(share / share.sum(), 0.1)
    share /= share.sum()
    chosen = None
    comps: list = []
    # The Laplace fit's own scale first (the t's tails already cover a posterior a little wider
    # than Gaussian: a wider proposal costs effective draws as its scale to the power of the
    # dimension, 1.5 on 18 parameters leaving 4 % of them); wider ones where the posterior is far
    # from Gaussian (few trials, a bound nearby).
    for inflate in (1.1, 1.5, 3.0):
        comps = [stats.multivariate_t(loc=m, shape=c * inflate ** 2, df=5, allow_singular=True) for m, c, _ in modes]
        draws, w, ess = _importance(obj, comps, share, n_particles, rng)
        if chosen is None or ess > chosen[2]:
            chosen = (draws, w, ess)
        if ess >= 0.1 * n_particles:
            break
    # Still few effective draws (a posterior bent by bounds and sparse cells that no Gaussian
    # around the optimum matches): adapt the proposal to the weighted draws themselves —
    # population Monte Carlo, a t matched to their mean and covariance beside the Laplace
    # components — until the weights even out.
    for _ in range(_PMC_ROUNDS):
        if chosen[2] >= 0.1 * n_particles:
            break
        d, w = chosen[0], chosen[1]
        mean = w @ d
        cov = np.cov(d.T, aweights=w) + 1e-9 * np.eye(d.shape[1])
        matched = stats.multivariate_t(loc=mean, shape=cov * 1.2 ** 2, df=5, allow_singular=True)
        draws, w, ess = _importance(obj, [*comps, matched], np.append(0.5 * share, 0.5), n_particles, rng)
        if ess > chosen[2]:
            chosen = (draws, w, ess)
    draws, w, ess = chosen
    return Particles(frame, draws, w, modes[0][0], ess, test, variant_test)


def _choose_variant(frame: Frame, obj: _Objective, optima: list, obs: Observations):
    """The plain band, or the asymmetric or curved one where a likelihood-ratio test at the
    optima rejects the plain band (the smallest p below VARIANT_LEVEL); each variant fitted from
    the plain optimum, which it nests (its parameter 0)."""
    best = optima[0]
    nll_plain = best.fun - obj.prior_term(best.x)
    tests: dict[str, tuple[float, float]] = {}
    fitted = {}
    for variant in ("asymmetric", "curved"):
        fv = dataclasses.replace(frame, variant=variant)
        ov = _Objective(fv, obs)
        start = np.insert(best.x, fv.extra_index, 0.0)
        res = _minimise(ov, start)
        lr = max(2.0 * (nll_plain - (res.fun - ov.prior_term(res.x))), 0.0)
        tests[variant] = (lr, float(stats.chi2.sf(lr, 1)))
        fitted[variant] = (fv, ov, res)
    pick = min(tests, key=lambda v: tests[v][1])
    if tests[pick][1] < VARIANT_LEVEL:
        fv, ov, res = fitted[pick]
        others = [r for r in (_minimise(ov, np.insert(o.x, fv.extra_index, 0.0)) for o in optima[1:3])]
        return fv, ov, sorted([res, *others], key=lambda r: r.fun), tests
    return frame, obj, optima, tests


def _importance(obj: _Objective, comps: list, share: np.ndarray, n: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """n draws from the mixture of `comps` (weights `share`), their normalised importance weights
    (posterior / mixture density) and effective sample size."""
    counts = rng.multinomial(n, share)
    draws = np.concatenate([comp.rvs(size=max(k, 1), random_state=rng).reshape(-1, obj.prior_mean.size)[:k]
                            for comp, k in zip(comps, counts)])
    log_q = special.logsumexp(np.stack([np.log(s) + comp.logpdf(draws) for s, comp in zip(share, comps)]), axis=0)
    logw = obj.log_posterior(draws) - log_q
    logw -= logw.max()
    w = np.exp(logw)
    w /= w.sum()
    return draws, w, float(1.0 / np.sum(w * w))


def log_evidence(obj: _Objective, optimum: optimize.OptimizeResult) -> float:
    """Laplace approximation of log p(trials | shape): the log posterior density at the optimum,
    the prior's normalisation included, plus the log volume of the Gaussian around it."""
    sign, logdet = np.linalg.slogdet(obj.precision(optimum.x))
    if sign <= 0:
        return -math.inf
    log_norm = float(np.sum(np.log(obj.prior_sd))) + 0.5 * obj.prior_sd.size * math.log(2.0 * math.pi)
    return -optimum.fun - log_norm + 0.5 * obj.prior_sd.size * math.log(2.0 * math.pi) - 0.5 * logdet


def _choose_x_shape(frame: Frame, obs: Observations, rng: np.random.Generator, n_random_starts: int):
    """(frame, objective, optima, (LR, df, p)) of the x-shape `auto` picks (see fit_posterior)."""
    smooth = dataclasses.replace(frame, x_shape="smooth")
    free = dataclasses.replace(frame, x_shape="free")
    obj_s = _Objective(smooth, obs)
    opt_s = _local_optima(obj_s, rng, n_random_starts)
    df = free.n_params - smooth.n_params
    if df <= 0 or not obs.n.size:
        return smooth, obj_s, opt_s, (0.0, 0, 1.0)
    obj_f = _Objective(free, obs)
    # The free shape starts from the smooth optimum read per x (and its own usual starts).
    start = opt_s[0].x.copy()
    d_s, d_f = smooth.d, free.d
    basis = smooth.powers(np.asarray(free.grid_x_mm))
    seeded = np.concatenate([start[:3], basis @ start[3:3 + d_s], basis @ start[3 + d_s:3 + 2 * d_s],
                             start[3 + 2 * d_s:]])
    opt_f = sorted([_minimise(obj_f, seeded)] + _local_optima(obj_f, rng, 0), key=lambda r: r.fun)
    nll_s = opt_s[0].fun - obj_s.prior_term(opt_s[0].x)
    nll_f = opt_f[0].fun - obj_f.prior_term(opt_f[0].x)
    lr = max(2.0 * (nll_s - nll_f), 0.0)
    p = float(stats.chi2.sf(lr, df))
    # Free per x only where the trials reject smooth and also favour free by the Laplace
    # approximation of their evidence (the priors' Occam factor: with few trials per x a free
    # shape fits noise, and its per-x counts then scatter the x interval).
    ev_s, ev_f = log_evidence(obj_s, opt_s[0]), log_evidence(obj_f, opt_f[0])
    if p < X_SHAPE_LEVEL and ev_f > ev_s:
        return free, obj_f, opt_f, (lr, df, p)
    if p < X_SHAPE_LEVEL:
        # The quadratic is rejected but the trials are too few for a free shape: the pooled one,
        # each x's departure from the quadratic shrunk toward it, where its evidence is the better.
        pooled = dataclasses.replace(frame, x_shape="pooled")
        obj_p = _Objective(pooled, obs)
        seeded = np.concatenate([start[:3 + d_s], np.zeros(d_f), start[3 + d_s:3 + 2 * d_s], np.zeros(d_f),
                                 start[3 + 2 * d_s:]])
        opt_p = [_minimise(obj_p, seeded)]
        if log_evidence(obj_p, opt_p[0]) > ev_s:
            return pooled, obj_p, opt_p, (lr, df, p)
    return smooth, obj_s, opt_s, (lr, df, p)


def weighted_quantile(values: np.ndarray, weight: np.ndarray, q: np.ndarray | float) -> np.ndarray:
    """Quantiles of a weighted sample (the weights need not be normalised)."""
    order = np.argsort(values)
    v, w = values[order], weight[order]
    cdf = (np.cumsum(w) - 0.5 * w) / w.sum()
    return np.interp(q, cdf, v)
