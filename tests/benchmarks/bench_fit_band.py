"""Fit time of 9100 trials: the band model's posterior with its intervals and verdicts (what
`fit --method band` reports), the whole `fit --method band` report (the maximum-likelihood
checks included), the maximum-likelihood band with its profile intervals and checks, and the
threshold fit with its bootstrap, against a plain pandas groupby + least squares of the same trials.

Run: pytest tests/benchmarks/bench_fit_band.py -s   (goal: band with intervals under 3 s)
"""

import time

import numpy as np
import pytest

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.checks import check_band
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.analysis.methods import fit_report
from flexflip_cli.analysis.threshold import threshold_fit
from flexflip_cli.model.fit import model_fit
from tests.planted import draw_truth


def _best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@pytest.mark.benchmark
def test_band_fit_time_against_a_groupby_baseline() -> None:
    rng = np.random.default_rng(0)
    df = draw_truth("floor_lapse", rng).trials(rng)

    def baseline() -> None:
        rates = df.groupby(["x_mm", "z_mm", "theta_deg"])["success"].mean().reset_index()
        feasible = rates[rates.success >= 0.6]
        np.polyfit(feasible.z_mm, feasible.theta_deg, 1)

    t_base = _best_of(baseline)
    t_band = _best_of(lambda: band_fit(df, n_draws=1000))
    fit = band_fit(df, n_draws=1000)
    t_checks = _best_of(lambda: check_band(band_fit(df, n_draws=0)))
    configs = count_configs(df)
    t_thr = _best_of(lambda: threshold_fit(configs, n_boot=1000, band=fit))
    print(f"\n9100 trials: groupby + least squares {t_base * 1e3:.1f} ms; "
          f"band with profile intervals and 1000 draws {t_band:.2f} s ({t_band / t_base:.0f}×); "
          f"band + checks {t_checks:.2f} s; threshold bootstrap given the band {t_thr:.2f} s")
    t_model = _best_of(lambda: model_fit(configs, 0.6, 0.7))
    t_report = _best_of(lambda: fit_report(df, "band", n_boot=1000), repeats=2)
    print(f"band model posterior (intervals, verdicts, x-shape and variant tests) {t_model:.2f} s "
          f"({t_model / t_base:.0f}× the groupby); the whole `fit --method band` {t_report:.2f} s")
    print(f"band fit with intervals: {t_report:.2f} s against the goal of 3 s")
