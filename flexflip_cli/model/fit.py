"""`flexflip fit --method band`: the band model's posterior, read as a law with 95 % intervals and
an x interval with a verdict for every x — the same model, the same computation and, on an adaptive
run, the same random numbers as the design's last decision, so the fit and the design give one
answer.

Why the posterior and not profile likelihood: on sparse and adaptive runs (a few hundred trials,
most cells untested) the likelihood is far from quadratic and the band's shape exponent often sits
at a bound, where profile intervals come out too narrow. The posterior — weak priors scaled to the
grid, a Laplace fit at each local optimum corrected by importance sampling — is measured on full,
partial, adaptive and sparse designs by `tests/benchmarks/bench_model_coverage.py`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flexflip_cli.analysis.law import NAN_PAIR, ConfigCounts, LawFit, check_fittable, r2_about_line
from flexflip_cli.errors import InputError
from flexflip_cli.model.band import VARIANTS, X_SHAPES, Frame, Observations, Particles, fit_posterior, weighted_quantile
from flexflip_cli.model.summary import (
    DEFAULT_P_TARGET, DEFAULT_X_TOLERANCE, X_RULES, Candidates, Evaluated, evaluate, feasible_counts,
    verdicts_json, x_intervals,
)

# The planner's random streams are tagged so; a fit outside a design decision draws from its own.
DESIGN_STREAM = 0xADA
FIT_BATCH = 1 << 20
N_PARTICLES = 2000


@dataclass(frozen=True)
class Context:
    """What a fit takes from the run beyond its trials: the grid the x interval counts over (all of
    it, tested or not), the full grid's repeats (the `grid` x rule's R), the x rule and tolerance,
    and which random stream reproduces the design's decision on the same trials."""

    axes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    repeats: int | None = None
    x_rule: str = "grid"
    x_tolerance: float = DEFAULT_X_TOLERANCE
    p_target: float = DEFAULT_P_TARGET
    x_shape: str = "auto"
    # The band across θ (model/band.py VARIANTS): `auto` takes the asymmetric or curved band where
    # the trials reject the plain one.
    variant: str = "auto"
    seed: int = 0
    batch: int = FIT_BATCH
    n_particles: int = N_PARTICLES
    # What the design said last (adaptive runs), to say so when the fit's settings differ.
    design_note: str | None = None

    def checked(self) -> Context:
        if self.x_rule not in X_RULES:
            raise InputError(f"--x-rule takes {' or '.join(X_RULES)}, got {self.x_rule!r}")
        if self.x_shape not in X_SHAPES:
            raise InputError(f"--x-shape takes {' or '.join(X_SHAPES)}, got {self.x_shape!r}")
        if self.variant not in VARIANTS:
            raise InputError(f"--shape takes {' or '.join(VARIANTS)}, got {self.variant!r}")
        if not (math.isfinite(self.x_tolerance) and 0 <= self.x_tolerance < 1):
            raise InputError(f"--x-tolerance must be in [0, 1), got {self.x_tolerance:g}")
        return self


def check_options(x_rule: str | None, x_tolerance: float | None, x_shape: str | None,
                  variant: str | None = None) -> None:
    """Refuse bad band-model options before any run is opened (InputError)."""
    Context(x_rule=x_rule or "grid", x_tolerance=DEFAULT_X_TOLERANCE if x_tolerance is None else x_tolerance,
            x_shape=x_shape or "auto", variant=variant or "auto").checked()


def context_of(source: object, *, x_rule: str | None = None, x_tolerance: float | None = None,
               x_shape: str | None = None, variant: str | None = None, seed: int = 0) -> Context:
    """The fit's context from a run (its manifest and design decisions); a CSV's from its trials."""
    from flexflip_cli.analysis.journal import read_manifest

    manifest = read_manifest(source) if not _is_csv(source) else {}
    axes = repeats = None
    grid = manifest.get("grid") if isinstance(manifest, dict) else None
    if isinstance(grid, dict):
        from flexflip_cli.errors import FlexflipError
        from flexflip_cli.grid import GridSpec

        try:
            spec = GridSpec.from_mapping(grid)
            axes, repeats = (spec.x.values(), spec.z.values(), spec.theta.values()), int(spec.repeats)
        except (FlexflipError, KeyError, TypeError, ValueError):  # unreadable: count over the tested cells
            axes = repeats = None
    adaptive = manifest.get("adaptive") if isinstance(manifest, dict) else None
    kw: dict[str, object] = {"seed": seed}
    note = None
    if isinstance(adaptive, dict):
        from flexflip_cli.stores.sqlite import read_batches

        run_rule = str(adaptive.get("x_rule", "rates"))
        run_tol = adaptive.get("x_tolerance")
        kw.update(x_rule=run_rule, p_target=float(adaptive.get("target_p_interval", DEFAULT_P_TARGET)),
                  n_particles=int(adaptive.get("n_particles", N_PARTICLES)), seed=int(manifest.get("seed", 0)))
        if run_tol is not None:
            kw["x_tolerance"] = float(run_tol)
        decisions = read_batches(source)
        if decisions and decisions[-1].get("law"):
            kw["batch"] = int(decisions[-1]["batch"])
        asked = {k: v for k, v in (("x_rule", x_rule), ("x_tolerance", x_tolerance)) if v is not None}
        run_shape = str(adaptive.get("x_shape", "smooth"))
        kw["x_shape"] = run_shape
        if any(kw.get(k) != v for k, v in asked.items()) or (x_shape not in (None, run_shape)):
            note = (f"the design of this run used x rule {run_rule}"
                    f"{'' if run_tol is None else f', x tolerance {run_tol:g}'} and the {run_shape} x-shape; "
                    "this fit's settings differ, so its answer may too")
    if x_rule is not None:
        kw["x_rule"] = x_rule
    if x_tolerance is not None:
        kw["x_tolerance"] = x_tolerance
    if x_shape is not None:
        kw["x_shape"] = x_shape
    if variant is not None:
        kw["variant"] = variant
    return Context(axes=axes, repeats=repeats, design_note=note, **kw).checked()


def _is_csv(source: object) -> bool:
    from pathlib import Path

    return isinstance(source, (str, Path)) and not Path(source).is_dir()


@dataclass(frozen=True)
class ModelFit:
    """The band model's posterior on a run's trials and what it says."""

    law: LawFit
    evaluated: Evaluated
    particles: Particles
    cand: Candidates
    context: Context
    configs: ConfigCounts
    p_mean: np.ndarray = field(repr=False)  # posterior mean P at every cell of `cand`

    @property
    def summary(self):
        return self.evaluated.summary

    def per_x(self) -> list[tuple[float, float, float, float]]:
        """(x mm, peak, width deg, P(in)) per grid x: the posterior means."""
        p = self.particles.trimmed()
        d = p.frame.d
        basis = p.frame.powers(self.cand.xs)
        w = p.weight
        peak = 1.0 / (1.0 + np.exp(-(p.beta[:, 3:3 + d] @ basis.T)))
        width = np.exp(p.beta[:, 3 + d:3 + 2 * d] @ basis.T)
        return [(float(x), float(w @ peak[:, j]), float(w @ width[:, j]), v[2])
                for j, (x, v) in enumerate(zip(self.cand.xs, self.summary.x_verdicts))]

    def model_json(self) -> dict[str, object]:
        p = self.particles.trimmed()
        w = p.weight
        floor = 0.5 / (1.0 + np.exp(-p.beta[:, 2]))
        kappa = 2.0 * np.exp(np.clip(p.beta[:, -1], -2.0, 2.0))
        rows = self.per_x()
        return {
            "formula": "P = floor + (peak(x) - floor) * exp(-0.5 * |(theta - a z - b) / w(x)|^shape)",
            "floor": float(w @ floor),
            "floor_ci95": [float(v) for v in weighted_quantile(floor, w, np.array([0.025, 0.975]))],
            "floor_identified": True,
            "floor_note": "posterior (prior: about 2 %, up to about 30 %)",
            "shape": float(w @ kappa),
            "x_basis": self.particles.frame.x_shape,
            "x_shape": self.particles.frame.x_shape,
            "x_shape_asked": self.context.x_shape,
            "x_shape_test": None if self.particles.x_shape_test is None else dict(zip(
                ("lr_statistic", "df", "p_value"), self.particles.x_shape_test)),
            "peak_per_x": {f"{x:g}": pk for x, pk, _, _ in rows},
            "lapse_per_x": {f"{x:g}": 1.0 - pk for x, pk, _, _ in rows},
            "width_deg_per_x": {f"{x:g}": wd for x, _, wd, _ in rows},
            "effective_sample_size": round(float(self.particles.ess), 1),
            "converged": True,
        }

    def draws_at(self, configs: ConfigCounts, n: int, seed: int) -> np.ndarray:
        """n posterior draws of the success probability at the configurations (n × n_configs):
        particles resampled by weight."""
        p = self.particles.trimmed()
        idx = np.random.default_rng([seed, 0xB007]).choice(p.weight.size, size=n, p=p.weight)
        return p.probability(configs.x_mm, configs.z_mm, configs.theta_deg, np.float64)[idx]

    def variant_json(self) -> dict[str, object]:
        frame, test = self.particles.frame, self.particles.variant_test
        out: dict[str, object] = {"variant": frame.variant, "variant_asked": self.context.variant,
                                  "variant_tests": None if test is None else {
                                      v: {"lr_statistic": round(lr, 4), "p_value": p} for v, (lr, p) in test.items()}}
        if self.summary.variant is not None:
            _, name, value, ci = self.summary.variant
            out[name] = value
            out[f"{name}_ci95"] = list(ci)
        return out

    def x_json(self) -> dict[str, object]:
        return {"x_rule": self.context.x_rule, "x_tolerance": self.context.x_tolerance,
                "x_verdicts": verdicts_json(self.summary.x_verdicts),
                "x_interval_most_likely_mm": list(self.summary.x_interval_mm) if self.summary.x_interval_mm else None,
                "p_x_interval_most_likely": round(self.summary.p_interval, 4)}

    def to_json(self) -> dict[str, object]:
        out = self.law.to_json()
        out["model"] = self.model_json()
        out["model"]["band"] = self.variant_json()
        out.update(self.x_json())
        return out


def model_fit(configs: ConfigCounts, threshold: float, x_fraction: float, context: Context | None = None) -> ModelFit:
    """The band model's posterior on counted trials, summarised over the context's grid."""
    ctx = (context or Context()).checked()
    check_fittable(configs)
    if ctx.axes is not None and _covers(ctx.axes, configs):
        xs, zs, ts = ctx.axes
    else:
        xs, zs, ts = (np.unique(v) for v in (configs.x_mm, configs.z_mm, configs.theta_deg))
    repeats = ctx.repeats if ctx.repeats is not None else max(1, int(round(float(np.median(configs.n)))))
    cand = Candidates.from_axes(xs, zs, ts, repeats, ctx.x_shape)
    obs = Observations(configs.x_mm.astype(float), configs.z_mm.astype(float), configs.theta_deg.astype(float),
                       configs.n.astype(float), configs.k.astype(float))
    rng = np.random.default_rng([ctx.seed, DESIGN_STREAM, ctx.batch])
    frame = Frame.from_axes(cand.xs, cand.zs, cand.thetas, ctx.x_shape, ctx.variant)
    particles = fit_posterior(frame, obs, rng, ctx.n_particles)
    ev = evaluate(particles, cand, obs.n_trials, threshold, x_fraction, ctx.x_rule, ctx.x_tolerance, ctx.p_target)
    s = ev.summary
    p_mean = ev.weight @ ev.p
    counts = feasible_counts(p_mean[None, :], cand, threshold, repeats if ctx.x_rule == "grid" else None)[0]
    lo, hi = x_intervals(ev.p, cand, threshold, x_fraction, counts=feasible_counts(
        ev.p, cand, threshold, repeats if ctx.x_rule == "grid" else None))
    x_lo = np.where(lo >= 0, cand.xs[np.clip(lo, 0, None)], np.nan)
    x_hi = np.where(hi >= 0, cand.xs[np.clip(hi, 0, None)], np.nan)
    in_span = s.x_interval_in_mm
    observed = configs.rate >= threshold
    r2, resid_sd = r2_about_line(configs.z_mm[observed], configs.theta_deg[observed], s.slope, s.intercept)
    law = LawFit(
        method="band",
        n_trials=int(configs.n.sum()),
        n_configs=int(configs.n.size),
        n_feasible=int((p_mean >= threshold).sum()),
        threshold=float(threshold),
        x_fraction=float(x_fraction),
        slope_deg_per_mm=s.slope,
        intercept_deg=s.intercept,
        r2=r2,
        slope_ci95=s.slope_ci95,
        intercept_ci95=s.intercept_ci95,
        x_interval_mm=in_span if in_span else NAN_PAIR,
        x_interval_ci95_mm=(_ends_ci(x_lo, ev.weight), _ends_ci(x_hi, ev.weight)),
        feasible_per_x=tuple((float(x), int(round(float(c)))) for x, c in zip(cand.xs, counts)),
        z_range_mm=(float(configs.z_mm.min()), float(configs.z_mm.max())),
        theta_range_deg=(float(configs.theta_deg.min()), float(configs.theta_deg.max())),
        residual_sd_deg=resid_sd,
        z_mid_mm=s.z_mid_mm,
        theta_mid_ci95=s.theta_mid_ci95,
        ci_method=(f"posterior 2.5–97.5 % quantiles ({_shape_text(particles, ctx)}; Laplace + importance sampling, "
                   f"effective sample {particles.ess:.0f} of {ctx.n_particles}); x interval: the x whose "
                   f"verdict is 'in' (x rule {ctx.x_rule}, P ≥ {ctx.p_target:g})"),
        x_end_frequency=(_end_frequency(x_lo, ev.weight, cand.xs), _end_frequency(x_hi, ev.weight, cand.xs)),
    )
    return ModelFit(law, ev, particles, cand, ctx, configs, p_mean)


def _shape_text(particles: Particles, ctx: Context) -> str:
    shape, variant = particles.frame.x_shape, particles.frame.variant
    text = f"{variant} band, {shape} x-shape"
    if ctx.x_shape == "auto" and particles.x_shape_test is not None:
        lr, df, p = particles.x_shape_test
        why = "the trials reject smooth" if shape == "free" else "smooth not rejected"
        text += f" ({why}: LR {lr:.1f} on {df} df, p {p:.2g})"
    if ctx.variant == "auto" and particles.variant_test:
        text += " (" + ", ".join(f"{v} LR p {p:.2g}" for v, (_, p) in particles.variant_test.items()) + ")"
    return text


def _covers(axes, configs: ConfigCounts) -> bool:
    """Whether every tested value lies on the context's grid (else count over the tested cells)."""
    return all(np.isin(np.unique(v), np.asarray(a, float)).all()
               for a, v in zip(axes, (configs.x_mm, configs.z_mm, configs.theta_deg)))


def _ends_ci(ends: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    ok = np.isfinite(ends)
    if w[ok].sum() < 0.5:
        return NAN_PAIR
    lo, hi = weighted_quantile(ends[ok], w[ok], np.array([0.025, 0.975]))
    return float(lo), float(hi)


def _end_frequency(ends: np.ndarray, w: np.ndarray, xs: np.ndarray) -> tuple[tuple[float, float], ...]:
    return tuple((float(x), float(w[ends == x].sum() / w.sum())) for x in xs)

