"""The adaptive design's stop on verdicts: trials used, x verdicts against the truth, the law's errors.

Run: python tests/benchmarks/bench_verdicts.py [--seeds N] [--scenario NAME ...]

Bands: the mock surrogate, the planted and plateau bands and the family of random bands of
bench_adaptive.py (none of them the model's shape; about half of the random ones with an x whose
expected count/best lies within 0.05 of the x rule's cut). The truth of each x is its count/best
on the count a full grid expects (each cell P(Binomial(5, p) ≥ 3) from the band's exact rates)
and the interval the rule gives on those counts. A verdict is wrong when it is `in` for an x
outside that interval or `out` for one inside, unless the x's true count/best lies within the
tolerance of the cut (where either answer is within tolerance, the verdict `at the cut` exists
for). Goals (issue "One model, one answer"): median ≤ 800 trials, no x wrong in ≥ 95 % of runs,
slope within 0.05 deg/mm and θ̂(mid-z) within 0.5° in ≥ 95 %.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[2]
for p in (ROOT, ROOT / "tests" / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from bench_adaptive import PlantedBand, PlateauBand, RandomBands, truth_from_model  # noqa: E402

from flexflip_cli.adaptive.planner import AdaptiveSettings, simulate  # noqa: E402
from flexflip_cli.grid import GridSpec  # noqa: E402

GOAL_TRIALS, GOAL_SLOPE, GOAL_THETA = 800, 0.05, 0.5


def _bands(name: str, seed: int, grid: GridSpec):
    if name == "random":
        return RandomBands().at(seed, grid)
    if name == "surrogate":
        from flexflip_cli.runner import outcome_model
        from flexflip_cli.sweeps import prepare_profile

        model = outcome_model(prepare_profile(None, True))
        return model, truth_from_model(model, grid, model.slope_deg_per_mm, model.intercept_deg)
    model = PlantedBand() if name == "planted" else PlateauBand()
    return model, truth_from_model(model, grid, model.slope, model.intercept)


def score(final: dict, truth, xs: np.ndarray, cut: float, tol: float) -> dict[str, object]:
    counts = np.asarray(truth.grid_counts, float)
    ratio = counts / counts.max()
    lo, hi = truth.grid_interval
    inside = (xs >= lo) & (xs <= hi)
    zone = np.abs(ratio - cut) <= tol
    wrong = []
    for j, v in enumerate(final["x_verdicts"]):
        if zone[j]:
            continue
        if (v["verdict"] == "in" and not inside[j]) or (v["verdict"] == "out" and inside[j]):
            wrong.append(f"{xs[j]:g}:{v['verdict']}")
    return {"wrong_x": " ".join(wrong), "n_wrong": len(wrong), "at_cut_truth": int(zone.sum()),
            "verdicts": " ".join(f"{v['x_mm']:g}:{v['verdict'][:3]}" for v in final["x_verdicts"])}


def run(names: list[str], seeds: int) -> pd.DataFrame:
    grid = GridSpec.paper()
    settings = AdaptiveSettings()
    xs = grid.x.values()
    rows = []
    for name in names:
        for seed in range(seeds):
            model, truth = _bands(name, seed, grid)
            t0 = time.perf_counter()
            sim = simulate(grid, settings, seed, model)
            final = sim.decisions[-1]
            law = final.summary.to_json()
            row = {"scenario": name, "seed": seed, "trials": len(sim.trials), "reason": final.reason,
                   "slope_err": abs(law["slope_deg_per_mm"] - truth.slope),
                   "theta_err": abs(law["theta_mid_deg"] - truth.theta_mid),
                   "max_choose_s": max(d.choose_s for d in sim.decisions), "wall_s": time.perf_counter() - t0,
                   **score(law, truth, xs, settings.x_fraction, settings.x_tolerance)}
            rows.append(row)
            print(f"  {name} {seed}: {row['trials']} trials ({row['reason']}); {row['verdicts']}; wrong {row['wrong_x'] or '-'}",
                  file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def table(df: pd.DataFrame) -> str:
    lines = ["| bands | runs | trials median (p90) | stopped on targets | no x wrong | slope within 0.05 | θ̂ within 0.5° | slowest batch (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, g in list(df.groupby("scenario", sort=False)) + [("all", df)]:
        lines.append(f"| {name} | {len(g)} | {g.trials.median():.0f} ({np.percentile(g.trials, 90):.0f}) "
                     f"| {(g.reason == 'targets met').mean():.0%} | {(g.n_wrong == 0).mean():.0%} "
                     f"| {(g.slope_err <= GOAL_SLOPE).mean():.0%} | {(g.theta_err <= GOAL_THETA).mean():.0%} "
                     f"| {g.max_choose_s.max():.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--scenario", action="append", choices=["surrogate", "planted", "plateau", "random"])
    ap.add_argument("--csv", type=Path)
    args = ap.parse_args(argv)
    df = run(args.scenario or ["surrogate", "planted", "plateau", "random"], args.seeds)
    if args.csv:
        df.to_csv(args.csv, index=False)
    out = table(df)
    print(out)
    return out


@pytest.mark.benchmark
def test_verdict_stops():
    main(["--seeds", "10"])


if __name__ == "__main__":
    main()
