"""Fitting 1 M trials from a CSV, against plain pandas on the same file in the same run.

Baseline: `pd.read_csv`, a groupby of the success rate per (x, z, θ), the feasible cells
(rate ≥ 0.6), and a least-squares line θ on z (`np.polyfit`) — the paper's analysis with nothing
else. flexflip: `load_trials` (the CSV checked and normalised) and `fit_report`, the library call
`flexflip fit --method M` makes with its defaults: the band model fitted for the intervals (the
threshold method's parametric bootstrap draws from it), 1000 draws, and the model checks. Goals (issue 14): threshold ≤ 1.5×, band ≤ 3×; also
printed: load_trials against `pd.read_csv` alone, the CPU time of each (pandas reads a large CSV on
several threads), and where a threshold fit's time goes once the trials are loaded — the library
calls `fit_report` makes, each timed on its own: the counts per configuration (which grow with the
trials) and the band model, its checks and the bootstrap (which do not: they work on the 1820
configurations).

Run: pytest tests/benchmarks/bench_fit.py -s
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import pandas as pd
import pytest

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.checks import check_band
from flexflip_cli.analysis.law import count_configs
from flexflip_cli.analysis.load import counted_trials, load_trials
from flexflip_cli.analysis.methods import fit_report
from flexflip_cli.analysis.threshold import threshold_fit

N_TRIALS = 1_000_000
ROUNDS = 7


def write_trials(path, n: int, seed: int = 0, text_success: bool = False) -> None:
    """n trials on the paper's grid, success drawn from a band around θ = −0.9 z + 120.5."""
    rng = np.random.default_rng(seed)
    x = rng.choice(np.arange(30.0, 91.0, 10.0), n)
    z = rng.choice(np.arange(116.0, 136.0), n)
    theta = rng.choice(np.arange(0.0, 13.0), n)
    p = 0.95 * np.exp(-0.5 * ((theta - (-0.9 * z + 120.5)) / (1.5 - np.abs(x - 60) / 60)) ** 2)
    success = rng.random(n) < p
    df = pd.DataFrame({"x_mm": x, "z_mm": z, "theta_deg": theta,
                       "success": np.where(success, "true", "false") if text_success else success.astype(int)})
    df.to_csv(path, index=False)


def plain_pandas(path) -> np.ndarray:
    df = pd.read_csv(path)
    rates = df.groupby(["x_mm", "z_mm", "theta_deg"])["success"].mean().reset_index()
    feasible = rates[rates["success"] >= 0.6]
    return np.polyfit(feasible["z_mm"], feasible["theta_deg"], 1)


def timed(fn) -> tuple[float, float]:
    """(wall, CPU) seconds of fn(); CPU counts every thread of the process."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def fit_parts(df: pd.DataFrame) -> dict[str, float]:
    """Wall seconds of each library call `fit_report(df, "threshold")` makes, in its order."""
    out = {}
    t0 = time.perf_counter()
    configs = count_configs(df)
    out["count_configs (per trial)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    band = band_fit(configs, slope_and_mid_only=True)  # as fit_report's threshold method
    out["band_fit (multi-start ML, profiles, 1000 draws)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    check_band(band)
    out["check_band (calibration, 3 LR fits)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    threshold_fit(configs, band=band)
    out["threshold_fit (rule, 1000-draw bootstrap)"] = time.perf_counter() - t0
    return out


@pytest.mark.benchmark
@pytest.mark.parametrize("text_success", [False, True], ids=["success-0-1", "success-true-false"])
def test_fit_of_a_million_trials(tmp_path, text_success):
    path = tmp_path / "trials.csv"
    write_trials(path, N_TRIALS, text_success=text_success)
    runs = {"pd.read_csv": lambda: pd.read_csv(path),
            "load_trials + counted_trials": lambda: counted_trials(load_trials(path))}
    if not text_success:
        runs.update({"plain pandas (read, groupby, OLS)": lambda: plain_pandas(path),
                     "fit --method threshold": lambda: fit_report(load_trials(path), "threshold"),
                     "fit --method band": lambda: fit_report(load_trials(path), "band")})
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    parts: dict[str, list[float]] = {}
    loaded = None if text_success else load_trials(path)
    for _ in range(ROUNDS):  # in turn, so a change of load hits every figure alike
        for name, fn in runs.items():
            times[name].append(timed(fn))
        if loaded is not None:
            for name, seconds in fit_parts(loaded).items():
                parts.setdefault(name, []).append(seconds)
    t = {name: statistics.median(w for w, _ in v) for name, v in times.items()}
    cpu = {name: statistics.median(c for _, c in v) for name, v in times.items()}
    print(f"\n{N_TRIALS:,} trials, success as {'true/false' if text_success else '0/1'}"
          f" (wall, median of {ROUNDS}; CPU of all threads in brackets):")
    print(f"  {'pd.read_csv':34s} {t['pd.read_csv']:6.2f} s [{cpu['pd.read_csv']:5.2f}]")
    name = "load_trials + counted_trials"
    print(f"  {name:34s} {t[name]:6.2f} s [{cpu[name]:5.2f}]   {t[name] / t['pd.read_csv']:4.2f}x read_csv")
    if not text_success:
        base_name = "plain pandas (read, groupby, OLS)"
        base, base_cpu = t[base_name], cpu[base_name]
        print(f"  {base_name:34s} {base:6.2f} s [{base_cpu:5.2f}]")
        for name, goal in (("fit --method threshold", 1.5), ("fit --method band", 3.0)):
            # Each round's ratio to the baseline run just before it, then their median: a
            # change of the machine's load between rounds does not enter the ratio.
            ratio = statistics.median(f[0] / b[0] for f, b in zip(times[name], times[base_name]))
            cpu_ratio = statistics.median(f[1] / b[1] for f, b in zip(times[name], times[base_name]))
            print(f"  {name:34s} {t[name]:6.2f} s [{cpu[name]:5.2f}]   {ratio:4.2f}x plain pandas "
                  f"(goal <= {goal:g}; CPU {cpu_ratio:4.2f}x; median of the rounds' ratios)")
        print("  a threshold fit of the loaded trials, call by call:")
        for name, seconds in parts.items():
            print(f"    {name:50s} {statistics.median(seconds):6.3f} s")
