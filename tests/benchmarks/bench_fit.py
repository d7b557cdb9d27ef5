"""Fitting 1 M trials from a CSV, against plain pandas on the same file in the same run.

Baseline: `pd.read_csv`, a groupby of the success rate per (x, z, θ), the feasible cells
(rate ≥ 0.6), and a least-squares line θ on z (`np.polyfit`) — the paper's analysis with nothing
else. flexflip: `load_trials` (the CSV checked and normalised) and `fit_report`, the library call
`flexflip fit --method M` makes with its defaults: the band model fitted for the intervals (the
threshold method's parametric bootstrap draws from it), 1000 draws, and the model checks. Goals (issue 14): threshold ≤ 1.5×, band ≤ 3×; also
printed: load_trials against `pd.read_csv` alone.

Run: pytest tests/benchmarks/bench_fit.py -s
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import pandas as pd
import pytest

from flexflip_cli.analysis.load import counted_trials, load_trials
from flexflip_cli.analysis.methods import fit_report

N_TRIALS = 1_000_000
ROUNDS = 3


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


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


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
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(ROUNDS):  # in turn, so a change of load hits every figure alike
        for name, fn in runs.items():
            times[name].append(timed(fn))
    t = {name: statistics.median(v) for name, v in times.items()}
    print(f"\n{N_TRIALS:,} trials, success as {'true/false' if text_success else '0/1'}:")
    print(f"  {'pd.read_csv':34s} {t['pd.read_csv']:6.2f} s")
    name = "load_trials + counted_trials"
    print(f"  {name:34s} {t[name]:6.2f} s   {t[name] / t['pd.read_csv']:4.2f}x read_csv")
    if not text_success:
        base = t["plain pandas (read, groupby, OLS)"]
        print(f"  {'plain pandas (read, groupby, OLS)':34s} {base:6.2f} s")
        for name, goal in (("fit --method threshold", 1.5), ("fit --method band", 3.0)):
            print(f"  {name:34s} {t[name]:6.2f} s   {t[name] / base:4.2f}x plain pandas (goal <= {goal:g})")
