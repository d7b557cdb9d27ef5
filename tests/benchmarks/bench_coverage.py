"""The coverage study README quotes: family × coverage × mean width of the 95 % intervals.

Run: pytest tests/benchmarks/bench_coverage.py -s   (FLEXFLIP_COVERAGE_SETS sets per family,
default 200; FLEXFLIP_COVERAGE_JOBS worker processes, default 2). Writes coverage.csv (one row
per data set) to the directory in FLEXFLIP_COVERAGE_OUT when set.
"""

import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd
import pytest

from tests.coverage import study, summary
from tests.planted import FAMILIES


def _family(args: tuple[str, int]) -> pd.DataFrame:
    family, n_sets = args
    return study((family,), n_sets=n_sets, n_draws=400)


@pytest.mark.benchmark
def test_coverage_table() -> None:
    n_sets = int(os.environ.get("FLEXFLIP_COVERAGE_SETS", "200"))
    jobs = int(os.environ.get("FLEXFLIP_COVERAGE_JOBS", "2"))
    with ProcessPoolExecutor(jobs) as pool:
        rows = pd.concat(pool.map(_family, [(f, n_sets) for f in FAMILIES]), ignore_index=True)
    out = os.environ.get("FLEXFLIP_COVERAGE_OUT")
    if out:
        rows.to_csv(Path(out) / "coverage.csv", index=False)
    table = summary(rows)
    print()
    print(format_table(table))
    holds = table[table.model_holds]
    assert (holds[["band_slope", "band_intercept", "band_mid"]] >= 0.90).all().all()


def format_table(table: pd.DataFrame) -> str:
    """A Markdown table: coverage in %, widths in the quantities' units."""
    lines = ["| family | model holds | sets | band slope | band intercept | band θ̂(mid-z) "
             "| slope width (deg/mm) | θ̂ width (deg) | threshold slope (rule's line) "
             "| threshold θ̂(mid-z) | threshold refused | same x interval as truth (band / thr) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for family, r in table.iterrows():
        lines.append(
            f"| {family} | {'yes' if r.model_holds else 'no'} | {int(r.n)} "
            f"| {100 * r.band_slope:.1f} % | {100 * r.band_intercept:.1f} % | {100 * r.band_mid:.1f} % "
            f"| {r.band_slope_width:.3f} | {r.band_mid_width:.2f} | {100 * r.thr_slope:.1f} % "
            f"| {100 * r.thr_mid:.1f} % | {100 * r.thr_null:.0f} % "
            f"| {100 * r.band_x_match:.0f} % / {100 * r.thr_x_match:.0f} % |")
    return "\n".join(lines)
