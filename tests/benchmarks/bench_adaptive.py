"""Adaptive design against a random design of the same budget and against the full grid.

Scenarios: the mock surrogate (truth: its own centre line), the paper rig's mechanics dry run
(truth: the band fit of its full grid, pooled over four seeds), and a planted band whose slope,
intercept and best x differ from the paper's (truth: its own centre line), a plateau band whose
x-shape (flat over four x, then a cliff) the posterior's quadratic cannot follow, and `random`: seed
k runs on RandomBand(k), a band drawn from seeded ranges (truth: its own centre line and the rule on
its exact rates). Every design is scored with the same posterior (flexflip_cli.adaptive) so that
only the choice of trials differs; the full grid is also read by `band_fit` (the `grid-band` row)
and by the paper's threshold method, as `flexflip fit` prints it (the `grid-fit` row).

Columns beyond the errors: x=full, the share of seeds whose x interval is the full grid's (same
seed); x=truth, the truth's interval (for the mechanics rig the band fit's); P(x) med and P≥0.9,
the posterior probability of the reported interval and how often it reaches the stop rule's 0.9;
x=rule, the share whose interval is the threshold rule applied to the true success rates (exact
for the surrogate and the planted band; for the mechanics rig estimated from MECHANICS_REPEATS
trials per cell, twice, independently, to show how settled the rule itself is there); x=grid, the
share whose interval is the full grid's most likely one (the rule on the feasible counts a full grid
expects from those rates, each cell P(Binomial(repeats, p) ≥ 0.6 · repeats); the truth lines give
how often a simulated full grid's threshold fit reports it); x=fit, the share whose interval is the
threshold fit's of the same seed's full grid. Each goal line also gives how often the design's
interval was the full grid's at its last decision within the goal's 1100 trials.

Run: python tests/benchmarks/bench_adaptive.py [--seeds 20] [--scenario NAME ...]
 or: pytest tests/benchmarks/bench_adaptive.py -s   (20 seeds; FLEXFLIP_BENCH_SEEDS overrides)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binom

from flexflip_cli.adaptive.planner import AdaptiveSettings, simulate, summarise
from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.threshold import threshold_fit
from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.backends.base import Judgement
from flexflip_cli.grid import GridSpec

ROOT = Path(__file__).resolve().parents[2]
GOAL_TRIALS, GOAL_SLOPE, GOAL_THETA = 1100, 0.05, 0.5
MECHANICS_REPEATS = 400  # trials per cell for the mechanics rig's own success rates (the rule's truth)


class PlantedBand:
    """A band unlike the paper's: θ = −0.6 z + 81.3 (6.0° at z = 125.5), best x 70 mm."""

    slope, intercept = -0.6, 81.3

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = 0.04 + 0.9 * np.exp(-(((x - 70.0) / 22.0) ** 2))
        width = 1.3 * np.exp(-(((x - 70.0) / 45.0) ** 2))
        d = theta - (self.slope * z + self.intercept)
        return 0.04 + (peak - 0.04) * np.exp(-0.5 * (d / width) ** 2)

    def decide(self, x_mm, z_mm, theta_deg, rng):
        ok = rng.random() < float(self.probability(x_mm, z_mm, theta_deg))
        return Judgement("success" if ok else "failure", None if ok else "no_contact", {})


class RandomBand(PlantedBand):
    """One of a family of bands drawn from seeded ranges, none of them the design's model: slope
    −1.2…0.3 deg/mm, θ̂(125.5 mm) 3–9°, width 0.7–2°, a Gaussian peak over x (best x 30–90 mm,
    fall-off 15–40 mm, 0.75–0.97), a floor up to 0.08, a width that grows or shrinks by up to 40 %
    over 60 mm of x, and a third of them flat-topped (exp(−½|d/w|⁴) across θ)."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng([31337, seed])
        self.slope, self.theta_at_125 = rng.uniform(-1.2, 0.3), rng.uniform(3.0, 9.0)
        self.intercept = self.theta_at_125 - 125.5 * self.slope
        self.width, self.best_x, self.fall_off = rng.uniform(0.7, 2.0), rng.uniform(30, 90), rng.uniform(15, 40)
        self.peak, self.floor = rng.uniform(0.75, 0.97), rng.uniform(0.0, 0.08)
        self.width_trend, self.power = rng.uniform(-0.4, 0.4), rng.choice([2.0, 2.0, 4.0])

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = self.floor + (self.peak - self.floor) * np.exp(-(((x - self.best_x) / self.fall_off) ** 2))
        width = self.width * np.clip(1.0 + self.width_trend * (x - self.best_x) / 60.0, 0.3, 3.0)
        d = theta - (self.slope * z + self.intercept)
        return self.floor + (peak - self.floor) * np.exp(-0.5 * np.abs(d / width) ** self.power)


class RandomBands:
    """The `random` scenario: seed k runs on RandomBand(k), scored against its own centre line and
    the rule on its exact rates."""

    def at(self, seed: int, grid: GridSpec) -> tuple[RandomBand, Truth]:
        band = RandomBand(seed)
        return band, truth_from_model(band, grid, band.slope, band.intercept)


class PlateauBand(PlantedBand):
    """A band whose x-shape no quadratic follows: θ = −0.75 z + 100 (5.875° at z = 125.5), the same
    peak 0.9 and width at x = 40–70 mm, then a cliff (peak 0.15 at 80 mm, the floor at 30 and 90)."""

    slope, intercept = -0.75, 100.0

    def probability(self, x, z, theta):
        x, z, theta = (np.asarray(v, float) for v in (x, z, theta))
        peak = np.interp(x, [30.0, 40.0, 70.0, 80.0, 90.0], [0.03, 0.9, 0.9, 0.15, 0.03])
        d = theta - (self.slope * z + self.intercept)
        return 0.03 + (peak - 0.03) * np.exp(-0.5 * (d / 1.3) ** 2)


def threshold_rule(p_per_x: np.ndarray, xs: np.ndarray, fraction: float = 0.7) -> tuple[float, float]:
    counts = p_per_x
    best = int(np.argmax(counts))
    lo = hi = best
    while lo > 0 and counts[lo - 1] >= fraction * counts[best]:
        lo -= 1
    while hi < len(xs) - 1 and counts[hi + 1] >= fraction * counts[best]:
        hi += 1
    return float(xs[lo]), float(xs[hi])


def run_grid(model: Any, grid: GridSpec, seed: int) -> np.ndarray:
    """The full grid, every trial seeded [seed, trial_index] as the mock rig does: rows x, z, θ, success."""
    configs = np.repeat(grid.configs(), grid.repeats, axis=0)
    out = np.empty((len(configs), 4))
    for i, (x, z, t) in enumerate(configs):
        j = model.decide(float(x), float(z), float(t), np.random.default_rng([seed, i]))
        out[i] = (x, z, t, 1.0 if j.outcome == "success" else 0.0)
    return out


def run_random(model: Any, grid: GridSpec, seed: int, n: int) -> np.ndarray:
    """n configurations drawn uniformly from the grid (a random design of the same budget)."""
    rng = np.random.default_rng([seed, 777])
    configs = grid.configs()[rng.integers(0, grid.n_configs, n)]
    out = np.empty((n, 4))
    for i, (x, z, t) in enumerate(configs):
        j = model.decide(float(x), float(z), float(t), np.random.default_rng([seed, 10_000_000 + i]))
        out[i] = (x, z, t, 1.0 if j.outcome == "success" else 0.0)
    return out


@dataclass(frozen=True)
class Truth:
    slope: float
    theta_mid: float
    x_interval: tuple[float, float]
    source: str
    # The threshold rule applied to the true success rates (exact, or estimated from many trials
    # per cell): feasible-cell count per grid x, and the interval it gives.
    rule_counts: tuple[int, ...] = ()
    rule_interval: tuple[float, float] | None = None
    rule_source: str = ""
    # Where the rates are estimated: the rule on a second, independent estimate of the same size.
    rule_check: tuple[tuple[int, ...], tuple[float, float]] | None = None
    # The full grid's most likely interval: the rule on the feasible counts a full grid expects
    # (each cell P(Binomial(repeats, p) ≥ 0.6 · repeats)), and the share of simulated full grids
    # whose threshold fit reports it (the ceiling of agreement with one full grid).
    grid_counts: tuple[float, ...] = ()
    grid_interval: tuple[float, float] | None = None
    grid_share: float = float("nan")


def rule_on_rates(p: np.ndarray, grid: GridSpec) -> tuple[tuple[int, ...], tuple[float, float]]:
    counts = (np.asarray(p) >= 0.6).reshape(len(grid.x.values()), -1).sum(axis=1)
    return tuple(int(c) for c in counts), threshold_rule(counts, grid.x.values())


def grid_rule(p: np.ndarray, grid: GridSpec, n_grids: int = 4000) -> dict[str, Any]:
    """The full grid's most likely x interval on rates p, and how often a full grid reports it:
    the threshold fit's rule on n_grids simulated full grids (binomial counts of each cell)."""
    p, xs = np.asarray(p, float), grid.x.values()
    need = int(np.ceil(0.6 * grid.repeats - 1e-9))
    counts = binom.sf(need - 1, grid.repeats, p).reshape(len(xs), -1).sum(axis=1)
    interval = threshold_rule(counts, xs)
    rng = np.random.default_rng([2024, 5])
    feasible = rng.binomial(grid.repeats, p, size=(n_grids, p.size)) >= need
    lo, hi = x_interval_from_counts(feasible.reshape(n_grids, len(xs), -1).sum(axis=2), 0.7)
    share = float(np.mean((xs[lo] == interval[0]) & (xs[hi] == interval[1])))
    return {"grid_counts": tuple(float(c) for c in counts), "grid_interval": interval, "grid_share": share}


def grid_margin(truth: Truth) -> float:
    """How far the x closest to the cut is from it, in count over the best x's (the full grid's counts)."""
    counts = np.asarray(truth.grid_counts, float)
    return float(np.min(np.abs(counts / counts.max() - 0.7)))


def estimated_rates(model: Any, grid: GridSpec, repeats: int, stream: int = 0) -> np.ndarray:
    """Success rate of every grid cell from `repeats` trials each (seeded apart from every design's)."""
    rates = np.empty(grid.n_configs)
    for i, (x, z, t) in enumerate(grid.configs()):
        rng = np.random.default_rng([4242, stream, i])
        rates[i] = sum(model.decide(float(x), float(z), float(t), rng).outcome == "success"
                       for _ in range(repeats)) / repeats
    return rates


def truth_from_model(model: Any, grid: GridSpec, slope: float, intercept: float) -> Truth:
    z_mid = 0.5 * (grid.z.start + grid.z.values()[-1])
    c = grid.configs()
    p = model.success_probability(*c.T) if hasattr(model, "success_probability") else model.probability(*c.T)
    counts, interval = rule_on_rates(p, grid)
    return Truth(slope, slope * z_mid + intercept, interval, "model centre line", counts, interval, "exact rates",
                 **grid_rule(p, grid))


def frame_of(rows: np.ndarray) -> pd.DataFrame:
    """Judged trials (x, z, θ, success) as the analysis commands read them."""
    df = pd.DataFrame(rows[:, :4], columns=["x_mm", "z_mm", "theta_deg", "success"])
    df["outcome"] = np.where(df["success"] == 1, "success", "failure")
    return df


def truth_from_band_fit(model: Any, grid: GridSpec) -> Truth:
    z_mid = 0.5 * (grid.z.start + grid.z.values()[-1])
    rows = np.concatenate([run_grid(model, grid, 1000 + k) for k in range(4)])
    law = band_fit(frame_of(rows), n_draws=0).law
    rates = estimated_rates(model, grid, MECHANICS_REPEATS)
    counts, interval = rule_on_rates(rates, grid)
    check = rule_on_rates(estimated_rates(model, grid, MECHANICS_REPEATS, stream=1), grid)
    return Truth(law.slope_deg_per_mm, law.slope_deg_per_mm * z_mid + law.intercept_deg,
                 tuple(law.x_interval_mm), "band fit of 4 pooled full grids", counts, interval,
                 f"rates from {MECHANICS_REPEATS} trials per cell, standard error ≤ {0.5 / MECHANICS_REPEATS ** 0.5:.3f}",
                 check, **grid_rule(rates, grid))


def rule_margin(truth: Truth) -> float:
    """How far (feasible cells) the x closest to the rule's cut is from it."""
    counts = np.asarray(truth.rule_counts, float)
    return float(np.min(np.abs(counts - 0.7 * counts.max())))


@dataclass(frozen=True)
class BandFitReading:
    """`fit --method band` of a set of trials, in the fields the table reads from a posterior summary."""

    slope: float
    theta_mid: float
    x_interval_mm: tuple[float, float] | None
    slope_half_width: float = np.nan
    theta_half_width: float = np.nan
    p_interval: float = np.nan

    @classmethod
    def of(cls, rows: np.ndarray, grid: GridSpec) -> BandFitReading:
        law = band_fit(frame_of(rows), n_draws=0).law
        z_mid = 0.5 * (grid.z.start + grid.z.values()[-1])
        x = tuple(float(v) for v in law.x_interval_mm) if law.x_interval_mm else None
        return cls(law.slope_deg_per_mm, law.slope_deg_per_mm * z_mid + law.intercept_deg, x)


@dataclass(frozen=True)
class ThresholdFitReading(BandFitReading):
    """`flexflip fit` of a full grid (the paper's threshold method), in the same fields."""

    @classmethod
    def of(cls, rows: np.ndarray, grid: GridSpec) -> ThresholdFitReading:
        law = threshold_fit(frame_of(rows), n_boot=0)
        z_mid = 0.5 * (grid.z.start + grid.z.values()[-1])
        return cls(law.slope_deg_per_mm, law.slope_deg_per_mm * z_mid + law.intercept_deg,
                   tuple(float(v) for v in law.x_interval_mm))


def scenarios() -> dict[str, tuple[Any, GridSpec, Truth]]:
    from flexflip_cli.runner import outcome_model
    from flexflip_cli.sweeps import prepare_profile

    grid = GridSpec.paper()
    surrogate = outcome_model(prepare_profile(None, True))
    mechanics = outcome_model(prepare_profile(ROOT / "hardware_profiles" / "paper_ur10.toml", True, "mechanics"))
    planted = PlantedBand()
    plateau = PlateauBand()
    return {
        "surrogate": (surrogate, grid, truth_from_model(surrogate, grid, surrogate.slope_deg_per_mm, surrogate.intercept_deg)),
        "mechanics": (mechanics, grid, None),  # truth computed lazily (four full grids)
        "planted": (planted, grid, truth_from_model(planted, grid, planted.slope, planted.intercept)),
        "plateau": (plateau, grid, truth_from_model(plateau, grid, plateau.slope, plateau.intercept)),
        "random": (RandomBands(), grid, None),  # a band and its truth per seed
    }


def bench(name: str, model: Any, grid: GridSpec, truth: Truth | None, seeds: list[int],
          settings: AdaptiveSettings) -> tuple[list[dict[str, Any]], Truth]:
    family = model if isinstance(model, RandomBands) else None
    truth = truth or (None if family else truth_from_band_fit(model, grid))
    law_only = replace(settings, targets=("slope", "theta"))
    rows = []
    for seed in seeds:
        if family:
            model, truth = family.at(seed, grid)
        t0 = time.perf_counter()
        sim = simulate(grid, settings, seed, model)
        wall = time.perf_counter() - t0
        sim_law = simulate(grid, law_only, seed, model)
        n = len(sim.trials)
        full = run_grid(model, grid, seed)
        # The ceiling for "the same x interval as the full grid": how often a second full grid
        # (other trial seeds, same rig) gives the first one's interval.
        other = run_grid(model, grid, seed + 50_000)
        designs = {"adaptive": (sim, sim.final), "law-only": (sim_law, sim_law.final),
                   "random": (None, summarise(grid, settings, run_random(model, grid, seed, n), seed)),
                   "full grid": (None, summarise(grid, settings, full, seed)),
                   "2nd-grid": (None, summarise(grid, settings, other, seed)),
                   "grid-band": (None, BandFitReading.of(full, grid)),
                   "grid-fit": (None, ThresholdFitReading.of(full, grid))}
        full_interval = designs["full grid"][1].x_interval_mm
        fit_interval = designs["grid-fit"][1].x_interval_mm
        # Baseline for the time to choose a batch, measured now: one band_fit of the same trials.
        t_fit = time.perf_counter()
        band_fit(frame_of(sim.trials), n_draws=0)
        t_fit = time.perf_counter() - t_fit
        for design, (run, s) in designs.items():
            choose = [d.choose_s for d in run.decisions] if run else [np.nan]
            settled = next((d.n_trials_before for d in run.decisions[1:]
                            if d.summary.slope_half_width <= settings.target_slope
                            and d.summary.theta_half_width <= settings.target_theta), np.nan) if run else np.nan
            # Had the budget been the goal's trials: the design's interval at its last decision within them.
            early = next((d.summary for d in reversed(run.decisions)
                          if d.summary is not None and d.n_trials_before <= GOAL_TRIALS), None) if run else None
            rows.append({
                "scenario": name, "seed": seed, "design": design,
                "x_vs_full_at_goal": float(early.x_interval_mm == full_interval) if early else np.nan,
                "x_vs_grid_at_goal": float(early.x_interval_mm is not None and tuple(early.x_interval_mm)
                                           == tuple(truth.grid_interval)) if early else np.nan,
                "trials": len(run.trials) if run else (n if design == "random" else len(full)),
                "rule_margin": rule_margin(truth),
                "slope_err": abs(s.slope - truth.slope), "theta_err": abs(s.theta_mid - truth.theta_mid),
                "slope_hw": s.slope_half_width, "theta_hw": s.theta_half_width,
                "x_vs_full": s.x_interval_mm == full_interval if design not in ("full grid", "grid-band", "grid-fit") else np.nan,
                "x_vs_fit": s.x_interval_mm == fit_interval if design not in ("grid-fit",) else np.nan,
                "x_vs_grid": s.x_interval_mm is not None and tuple(s.x_interval_mm) == tuple(truth.grid_interval),
                "grid_margin": grid_margin(truth),
                "x_vs_truth": s.x_interval_mm is not None and tuple(s.x_interval_mm) == tuple(truth.x_interval),
                "x_vs_rule": s.x_interval_mm is not None and tuple(s.x_interval_mm) == tuple(truth.rule_interval),
                "p_interval": s.p_interval,
                "x_interval": "–".join(f"{v:g}" for v in s.x_interval_mm) if s.x_interval_mm else "none",
                "law_settled_at": settled,
                "median_choose_s": float(np.median(choose)),
                "max_choose_s": max(choose),
                "band_fit_s": t_fit if run else np.nan,
                "reason": run.decisions[-1].reason if run else "",
            })
        print(f"  {name} seed {seed}: {n} trials ({sim.decisions[-1].reason}), slope {sim.final.slope:+.3f} "
              f"θ̂ {sim.final.theta_mid:.2f} x {sim.final.x_interval_mm}; law only {len(sim_law.trials)} trials, "
              f"slope {sim_law.final.slope:+.3f} [{wall:.0f} s]", file=sys.stderr, flush=True)
    return rows, (None if family else truth)


def table(rows: list[dict[str, Any]], truths: dict[str, Truth]) -> str:
    df = pd.DataFrame(rows)
    lines = [f"{'scenario':<10} {'design':<9} {'trials med':>10} {'p90':>6} {'|Δslope| med':>12} {'≤0.05':>6} "
             f"{'|Δθ̂| med':>9} {'≤0.5°':>6} {'both':>6} {'x=full':>7} {'x=truth':>7} {'P(x) med':>8} {'P≥0.9':>6} {'x=rule':>6} "
             f"{'x=grid':>6} {'x=fit':>6} {'law settled med':>15}"]
    for (scen, design), g in df.groupby(["scenario", "design"], sort=False):
        both = ((g.slope_err <= GOAL_SLOPE) & (g.theta_err <= GOAL_THETA)).mean()
        settled = f"{g.law_settled_at.median():>15.0f}" if g.law_settled_at.notna().any() else f"{'':>15}"
        x_full = f"{g.x_vs_full.mean():>7.0%}" if g.x_vs_full.notna().any() else f"{'—':>7}"
        x_fit = f"{g.x_vs_fit.mean():>6.0%}" if g.x_vs_fit.notna().any() else f"{'—':>6}"
        has_p = g.p_interval.notna().any()  # a band fit gives no posterior probability
        p_med = f"{g.p_interval.median():>8.2f}" if has_p else f"{'—':>8}"
        p_hit = f"{(g.p_interval >= 0.9).mean():>6.0%}" if has_p else f"{'—':>6}"
        lines.append(
            f"{scen:<10} {design:<9} {g.trials.median():>10.0f} {np.percentile(g.trials, 90):>6.0f} "
            f"{g.slope_err.median():>12.4f} {(g.slope_err <= GOAL_SLOPE).mean():>6.0%} {g.theta_err.median():>9.3f} "
            f"{(g.theta_err <= GOAL_THETA).mean():>6.0%} {both:>6.0%} {x_full} {g.x_vs_truth.mean():>7.0%} "
            f"{p_med} {p_hit} {g.x_vs_rule.mean():>6.0%} {g.x_vs_grid.mean():>6.0%} {x_fit} {settled}")
    ad_all = df[df.design.isin(["adaptive", "law-only"])]
    lines.append("")
    lines.append(f"choosing one batch: median {ad_all.median_choose_s.median():.2f} s, slowest {ad_all.max_choose_s.max():.2f} s"
                 f" (goal ≤ 2 s); baseline measured in the same run: one band_fit of a final adaptive run's trials,"
                 f" median {ad_all.band_fit_s.median():.2f} s (ratio {ad_all.median_choose_s.median() / ad_all.band_fit_s.median():.2f}×)")
    lines.append("")
    for scen, t in truths.items():
        if t is None:
            continue
        lines.append(f"truth {scen}: slope {t.slope:+.4f} deg/mm, θ̂(mid-z) {t.theta_mid:.3f}°, x {t.x_interval} ({t.source})")
        best = max(t.rule_counts)
        lines.append(f"  rule on the true rates ({t.rule_source}): feasible cells per x {list(t.rule_counts)}, "
                     f"cut 0.7 × {best} = {0.7 * best:.1f}, x {t.rule_interval}")
        lines.append(f"  the full grid's most likely interval: expected feasible cells per x "
                     f"{[round(c, 1) for c in t.grid_counts]}, cut 0.7 × {max(t.grid_counts):.1f} = "
                     f"{0.7 * max(t.grid_counts):.1f}, x {t.grid_interval}; a full grid's threshold fit reports it "
                     f"{t.grid_share:.0%} of the time (4000 simulated grids)")
        if t.rule_check:
            counts, interval = t.rule_check
            lines.append(f"  the same from a second, independent estimate of the rates: feasible cells per x {list(counts)}, "
                         f"cut 0.7 × {max(counts)} = {0.7 * max(counts):.1f}, x {interval}")
    if "random" in set(df.scenario):
        lines += random_lines(df[df.scenario == "random"])
    for scen, sc in df.groupby("scenario", sort=False):
        if scen == "random":
            continue
        seen = sc[sc.design == "full grid"].x_interval.value_counts()
        lines.append(f"x interval of the full grid ({scen}): " + ", ".join(f"{k} in {v} of {seen.sum()} seeds" for k, v in seen.items()))
    for scen, sc in df.groupby("scenario", sort=False):
        ceiling = sc[sc.design == "2nd-grid"].x_vs_full.mean()
        fit = sc[sc.design == "grid-fit"]
        for design in ("adaptive", "law-only"):
            g = sc[sc.design == design]
            both = ((g.slope_err <= GOAL_SLOPE) & (g.theta_err <= GOAL_THETA)).mean()
            ok = g.trials.median() <= GOAL_TRIALS and both >= 0.9 and (design == "law-only" or g.x_vs_grid.mean() >= 0.9)
            x_part = (f", x interval = the full grid's most likely in {g.x_vs_grid.mean():.0%} (at {GOAL_TRIALS} "
                      f"trials: {g.x_vs_grid_at_goal.mean():.0%}; a full grid's own threshold fit: {fit.x_vs_grid.mean():.0%});"
                      f" = the same seed's full grid, threshold fit, in {g.x_vs_fit.mean():.0%} (a second full grid's"
                      f" fit: {sc[sc.design == '2nd-grid'].x_vs_fit.mean():.0%}), through the posterior in"
                      f" {g.x_vs_full.mean():.0%} (at {GOAL_TRIALS} trials: {g.x_vs_full_at_goal.mean():.0%}; a second"
                      f" full grid: {ceiling:.0%}); the rule's on the true rates in {g.x_vs_rule.mean():.0%}"
                      if design == "adaptive" else " (x interval not asked for)")
            lines.append(f"goal {scen} {design}: median {g.trials.median():.0f} ≤ {GOAL_TRIALS}, both errors within goal in "
                         f"{both:.0%} ≥ 90 %{x_part}: {'met' if ok else 'NOT met'}")
    return "\n".join(lines)


def random_lines(sc: pd.DataFrame) -> list[str]:
    """The random bands: how often each design's x interval is the rule's on the band's exact
    rates, over all bands and over those whose every x is ≥ 2 cells from the cut, and how often the
    design is right when it stops on its targets (P ≥ 0.9 twice in a row)."""
    per_band = sc[sc.design == "adaptive"]
    clear = set(per_band.seed[per_band.rule_margin >= 2])
    out = [f"random bands: {len(per_band)} bands (RandomBand(seed)); in {len(per_band) - len(clear)} of them an x is "
           f"within 2 feasible cells of the rule's cut"]
    for design in ("adaptive", "random", "full grid", "2nd-grid", "grid-band", "grid-fit"):
        g = sc[sc.design == design]
        g_clear = g[g.seed.isin(clear)]
        out.append(f"  x = rule on the exact rates, {design}: {g.x_vs_rule.mean():.0%} of all bands, "
                   f"{g_clear.x_vs_rule.mean():.0%} of the {len(g_clear)} with every x ≥ 2 cells from the cut")
    clear_grid = set(per_band.seed[per_band.grid_margin >= 0.05])
    out.append(f"  in {len(per_band) - len(clear_grid)} bands an x's expected count is within 0.05 of the cut (count/best)")
    for design in ("adaptive", "random", "full grid", "grid-band", "grid-fit"):
        g = sc[sc.design == design]
        g_clear = g[g.seed.isin(clear_grid)]
        out.append(f"  x = the full grid's most likely, {design}: {g.x_vs_grid.mean():.0%} of all bands, "
                   f"{g_clear.x_vs_grid.mean():.0%} of the {len(g_clear)} with every x ≥ 0.05 from the cut")
    stopped = per_band[per_band.reason == "targets met"]
    out.append(f"  the adaptive design stopped on its targets in {len(stopped)} of {len(per_band)} bands and its "
               f"interval was the full grid's most likely in {int(stopped.x_vs_grid.sum())} of them (the rule's on "
               f"the rates in {int(stopped.x_vs_rule.sum())}); the other {len(per_band) - len(stopped)} ran to "
               f"--max-trials, naming the x still undecided")
    wrong = stopped[~stopped.x_vs_grid.astype(bool)]
    out.append(f"  of the {len(wrong)} stops on another interval, {int((wrong.grid_margin < 0.05).sum())} were on bands "
               f"with an x within 0.05 of the cut")
    return out


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scenario", action="append", choices=["surrogate", "mechanics", "planted", "plateau", "random"])
    ap.add_argument("--csv", type=Path, help="Also write the per-seed rows here.")
    args = ap.parse_args(argv)
    settings = AdaptiveSettings()
    rows, truths = [], {}
    for name, (model, grid, truth) in scenarios().items():
        if args.scenario and name not in args.scenario:
            continue
        r, truths[name] = bench(name, model, grid, truth, list(range(args.seeds)), settings)
        rows += r
    if args.csv:
        pd.DataFrame(rows).to_csv(args.csv, index=False)
    out = table(rows, truths)
    print(out)
    return out


@pytest.mark.benchmark
def test_adaptive_against_random_and_full_grid():
    main(["--seeds", os.environ.get("FLEXFLIP_BENCH_SEEDS", "20")])


if __name__ == "__main__":
    main()
