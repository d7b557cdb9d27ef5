"""`flexflip compare`'s test: how often it rejects two runs planted with the same truth (its
false-rejection rate, nominal 5 %), and how often it finds a planted difference of slope (power).

Run: python tests/benchmarks/bench_compare.py [--pairs N] [--method band|threshold] [--delta 0.1]

Each pair is two independent planted sweeps (tests/synthetic.py's band, x 50–70 mm, the paper's z
and θ, 3 repeats: 2340 trials each) with seeds 2i and 2i + 1; run B's slope is the truth's plus
`--delta` (its intercept moved so θ̂ at 125.5 mm stays the same) for the power study.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from flexflip_cli.analysis.compare import compare_reports  # noqa: E402
from flexflip_cli.analysis.methods import fit_report  # noqa: E402
from tests.synthetic import PlantedBand, make_band_trials  # noqa: E402

TRUTH = PlantedBand(x_mm=(50, 60, 70), repeats=3)


def with_slope(truth: PlantedBand, delta: float) -> PlantedBand:
    """The truth with its slope moved by `delta`, θ̂(125.5) kept."""
    from dataclasses import replace

    slope = truth.slope_deg_per_mm + delta
    return replace(truth, slope_deg_per_mm=slope, intercept_deg=truth.intercept_deg - delta * 125.5)


def study(pairs: int, method: str = "band", delta: float = 0.0, n_boot: int = 1000) -> list[tuple[float, float]]:
    """(p of the slope, p of θ̂(mid-z)) of each pair."""
    out = []
    for i in range(pairs):
        t0 = time.perf_counter()
        a = fit_report(make_band_trials(2 * i, TRUTH), method, n_boot=n_boot, seed=0)
        b = fit_report(make_band_trials(2 * i + 1, with_slope(TRUTH, delta)), method, n_boot=n_boot, seed=0)
        c = compare_reports("A", a, "B", b)
        out.append((c.slope.p_value, c.theta_ref.p_value))
        print(f"  pair {i}: p slope {c.slope.p_value:.3f}, p θ̂ {c.theta_ref.p_value:.3f} "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    return out


def rejection(ps: list[tuple[float, float]], alpha: float = 0.05) -> tuple[float, float]:
    return tuple(sum(p[j] < alpha for p in ps if math.isfinite(p[j])) / len(ps) for j in (0, 1))


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--method", default="band", choices=["band", "threshold"])
    ap.add_argument("--delta", type=float, default=0.1, help="slope difference of the power study (deg/mm)")
    args = ap.parse_args(argv)
    null = rejection(study(args.pairs, args.method))
    power = rejection(study(max(args.pairs // 4, 1), args.method, args.delta))
    out = (f"| method | pairs | rejected, same truth: slope | θ̂(125.5) | pairs | slope differs by {args.delta:g}: found |\n"
           f"|---|---|---|---|---|---|\n"
           f"| {args.method} | {args.pairs} | {null[0]:.1%} | {null[1]:.1%} | {max(args.pairs // 4, 1)} | {power[0]:.0%} |")
    print(out)
    return out


@pytest.mark.slow
@pytest.mark.benchmark
def test_compare_rejects_at_about_its_nominal_rate():
    null = rejection(study(20))
    # 20 pairs at 5 %: 1 expected; 4 or more of 20 has probability 1.6 % if the test holds its rate.
    assert null[0] <= 0.15 and null[1] <= 0.15, null
    assert rejection(study(3, delta=0.1))[0] == 1.0


if __name__ == "__main__":
    main()
