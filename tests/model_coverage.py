"""Coverage of the band model's 95 % intervals on every kind of design the tool produces.

Shared by the fast test (tests/test_model_coverage.py) and the full study
(tests/benchmarks/bench_model_coverage.py). The truths come from tests/planted.py, a generator
written apart from the model (its bands are Gaussian or flat-topped with logistic edges, its peak
and width per x a Gaussian profile that no polynomial of the model's follows exactly). Designs:

- `full`: the paper's grid, every cell its repeats (5, or 3 for the `three_repeats` family);
- `subset`: a random 300–1200 of the full grid's trials;
- `adaptive`: the adaptive design (flexflip_cli.adaptive) run on the truth, its trials drawn by
  the truth's own mechanism;
- `sparse`: 2 repeats per cell on a z step of 2 mm.

Each data set gives, for the slope and θ̂ at the grid's mid-z, whether the interval holds the
planted value and the standardised error (estimate − truth) / (half-width / 1.96).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import replace

import numpy as np
import pandas as pd

from flexflip_cli.analysis.law import count_configs
from flexflip_cli.model.fit import Context, model_fit
from tests.planted import PAPER_Z, Truth, draw_truth

DESIGNS = ("full", "subset", "adaptive", "sparse")
FAMILIES = ("clipped", "floor_lapse", "x_varying", "flat_top")


class _Outcome:
    """A truth as the adaptive simulation's outcome model (`decide(x, z, θ, rng)`)."""

    def __init__(self, truth: Truth) -> None:
        self.truth = truth

    def decide(self, x_mm, z_mm, theta_deg, rng):
        from flexflip_cli.backends.base import Judgement

        x, z, t = (np.array([float(v)]) for v in (x_mm, z_mm, theta_deg))
        chance = rng.random() < self.truth.floor
        lapsed = rng.random() < self.truth.lapse
        on_band = rng.random() < float(self.truth.core(x, z, t)[0])
        ok = bool(chance or (not lapsed and on_band))
        return Judgement("success" if ok else "failure", None if ok else "no_contact", {})


def _grid_of(truth: Truth):
    from flexflip_cli.grid import AxisRange, GridSpec

    def axis(values, name):
        v = np.asarray(values, float)
        step = float(v[1] - v[0]) if v.size > 1 else 1.0
        return AxisRange.checked(float(v[0]), float(v[-1]), step, name)

    return GridSpec(axis(truth.x_mm, "x"), axis(truth.z_mm, "z"), axis(truth.theta_deg, "theta"), truth.repeats)


def planted(design: str, family: str, seed: int) -> tuple[Truth, pd.DataFrame]:
    """One planted data set of a design and a family: the truth and its trials."""
    rng = np.random.default_rng([zlib.crc32(f"{design}/{family}".encode()), seed])
    truth = draw_truth(family, rng)
    if design == "sparse":
        truth = replace(truth, repeats=2, z_mm=PAPER_Z[::2])
    if design == "adaptive":
        from flexflip_cli.adaptive.planner import AdaptiveSettings, simulate

        sim = simulate(_grid_of(truth), AdaptiveSettings(), int(rng.integers(0, 2**31)), _Outcome(truth))
        t = sim.trials
        return truth, pd.DataFrame({"x_mm": t[:, 0], "z_mm": t[:, 1], "theta_deg": t[:, 2], "success": t[:, 3],
                                    "outcome": np.where(t[:, 3] > 0, "success", "failure")})
    df = truth.trials(rng)
    if design == "subset":
        n = int(rng.integers(300, 1201))
        df = df.iloc[np.sort(rng.choice(len(df), size=n, replace=False))].reset_index(drop=True)
    return truth, df


def one(design: str, family: str, seed: int, x_shape: str = "auto") -> dict[str, object]:
    """Fit one planted data set; coverage indicators and standardised errors."""
    truth, df = planted(design, family, seed)
    configs = count_configs(df)
    axes = tuple(np.asarray(a, float) for a in (truth.x_mm, truth.z_mm, truth.theta_deg))
    fit = model_fit(configs, 0.6, 0.7, Context(axes=axes, repeats=truth.repeats, x_shape=x_shape, seed=seed))
    law = fit.law
    z_mid = law.z_mid_mm
    true_mid = truth.centre_mid(z_mid)
    out: dict[str, object] = {"design": design, "family": family, "seed": seed, "n_trials": law.n_trials,
                              "x_shape": fit.particles.frame.x_shape, "variant": fit.particles.frame.variant,
                              "ess": fit.particles.ess}
    for name, est, ci, true in (("slope", law.slope_deg_per_mm, law.slope_ci95, truth.centre_line()[0]),
                                ("mid", law.theta_mid_deg, law.theta_mid_ci95, true_mid)):
        half = 0.5 * (ci[1] - ci[0])
        out[f"{name}_covered"] = float(ci[0] <= true <= ci[1])
        out[f"{name}_z"] = (est - true) / (half / 1.96) if half > 0 else math.nan
        out[f"{name}_half_width"] = half
    return out


def study(designs=DESIGNS, families=FAMILIES, n_sets: int = 10, first_seed: int = 0,
          x_shape: str = "auto") -> pd.DataFrame:
    return pd.DataFrame([one(d, f, s, x_shape) for d in designs for f in families
                         for s in range(first_seed, first_seed + n_sets)])


def summary(rows: pd.DataFrame) -> pd.DataFrame:
    """Per design: sets, median trials, coverage and the SD of the standardised errors."""
    g = rows.groupby("design", sort=False)
    return pd.DataFrame({
        "sets": g.size(),
        "median_trials": g["n_trials"].median(),
        "slope_coverage": g["slope_covered"].mean(),
        "slope_z_sd": g["slope_z"].std(),
        "mid_coverage": g["mid_covered"].mean(),
        "mid_z_sd": g["mid_z"].std(),
        "slope_half_width": g["slope_half_width"].median(),
        "mid_half_width": g["mid_half_width"].median(),
    })


def format_table(table: pd.DataFrame) -> str:
    lines = ["| design | sets | trials (median) | slope covered | slope error SD | θ̂(mid-z) covered "
             "| θ̂ error SD | slope half-width | θ̂ half-width |",
             "|---|---|---|---|---|---|---|---|---|"]
    for design, r in table.iterrows():
        lines.append(f"| {design} | {int(r.sets)} | {r.median_trials:.0f} | {100 * r.slope_coverage:.1f} % "
                     f"| {r.slope_z_sd:.2f} | {100 * r.mid_coverage:.1f} % | {r.mid_z_sd:.2f} "
                     f"| {r.slope_half_width:.3f} | {r.mid_half_width:.2f} |")
    return "\n".join(lines)


def one_threshold(family: str, seed: int, n_boot: int = 400) -> dict[str, object]:
    """The paper's threshold method on a full planted grid, as `fit` runs it: whether its 95 %
    intervals hold what the rule estimates (its line on the planted rates), or are refused."""
    from flexflip_cli.analysis.methods import fit_report

    truth, df = planted("full", family, seed)
    axes = tuple(np.asarray(a, float) for a in (truth.x_mm, truth.z_mm, truth.theta_deg))
    rep = fit_report(df, "threshold", n_boot=n_boot, seed=seed, context=Context(axes=axes, repeats=truth.repeats, seed=seed))
    law = rep.threshold
    slope, intercept = truth.rule_line()
    mid = slope * law.z_mid_mm + intercept
    refused = not all(math.isfinite(v) for v in law.slope_ci95)
    return {"family": family, "seed": seed, "variant": rep.model.particles.frame.variant if rep.model else "",
            "refused": float(refused),
            "slope_covered": math.nan if refused else float(law.slope_ci95[0] <= slope <= law.slope_ci95[1]),
            "mid_covered": math.nan if refused else float(law.theta_mid_ci95[0] <= mid <= law.theta_mid_ci95[1])}
