"""The band model's coverage on every kind of design, the table README quotes.

Run: python tests/benchmarks/bench_model_coverage.py [--sets N] [--jobs J] [--out DIR]
(or pytest tests/benchmarks/bench_model_coverage.py -s, FLEXFLIP_COVERAGE_SETS sets per family
and design, default 25). Four designs (full grid, random 300–1200-trial subsets, adaptive runs,
2 repeats on a z step of 2 mm) × four planted families (tests/planted.py, written apart from the
model) × N sets; per design, how often the 95 % intervals hold the planted slope and θ̂ at mid-z,
and the SD of (estimate − truth) / (half-width / 1.96), 1 for a calibrated interval.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.model_coverage import DESIGNS, FAMILIES, format_table, one_threshold, study, summary  # noqa: E402
from tests.planted import VARIANT_FAMILIES  # noqa: E402


def _cell(args: tuple[str, str, int]) -> pd.DataFrame:
    design, family, n_sets = args
    return study((design,), (family,), n_sets=n_sets)


def _variants(args: tuple[str, int]) -> pd.DataFrame:
    family, n_sets = args
    band = study(("full",), (family,), n_sets=n_sets)
    thr = pd.DataFrame([one_threshold(family, s) for s in range(n_sets)])
    return band.merge(thr, on=["family", "seed"], suffixes=("", "_thr"))


def variant_lines(rows: pd.DataFrame) -> str:
    out = []
    for family, g in rows.groupby("family", sort=False):
        chosen = g["variant"].value_counts().to_dict()
        out.append(f"{family}: {len(g)} full grids, variant chosen {chosen}; band slope covered "
                   f"{g.slope_covered.mean():.0%}, θ̂(mid-z) {g.mid_covered.mean():.0%} (error SD {g.slope_z.std():.2f}, "
                   f"{g.mid_z.std():.2f}); threshold (its rule's line) slope {g.slope_covered_thr.mean():.0%}, "
                   f"θ̂ {g.mid_covered_thr.mean():.0%}, refused {g.refused.mean():.0%}")
    return "\n".join(out)


def run(n_sets: int, jobs: int) -> pd.DataFrame:
    cells = [(d, f, n_sets) for d in DESIGNS for f in FAMILIES]
    with ProcessPoolExecutor(jobs) as pool:
        return pd.concat(pool.map(_cell, cells), ignore_index=True)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sets", type=int, default=25)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = run(args.sets, args.jobs)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        rows.to_csv(args.out / "model_coverage.csv", index=False)
    with ProcessPoolExecutor(args.jobs) as pool:
        variants = pd.concat(pool.map(_variants, [(f, args.sets) for f in VARIANT_FAMILIES]), ignore_index=True)
    if args.out:
        variants.to_csv(args.out / "model_coverage_variants.csv", index=False)
    text = format_table(summary(rows)) + "\n\n" + variant_lines(variants)
    by_family = rows.groupby(["design", "family"])[["slope_covered", "mid_covered"]].mean().round(3)
    text += f"\n\nper design and family:\n{by_family.to_string()}\n({time.perf_counter() - t0:.0f} s)"
    print(text)
    return text


@pytest.mark.benchmark
def test_model_coverage_table() -> None:
    main(["--sets", os.environ.get("FLEXFLIP_COVERAGE_SETS", "25")])


if __name__ == "__main__":
    main()
