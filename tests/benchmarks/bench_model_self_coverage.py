"""The band model's coverage on data drawn from the model itself: its inference alone.

Run: python tests/benchmarks/bench_model_self_coverage.py [--sets N]

Each set: a planted truth of tests/planted.py (families in turn) on the full grid, the model's
smooth plain band fitted to it, and that fit's MAP parameters taken as the truth; then a random
300–1200 of the grid's trials drawn from the model's own success probabilities at those
parameters, and the posterior refitted (smooth, plain). How often its 95 % intervals hold the
slope and θ̂(mid-z) it was drawn from, and the SD of (estimate − truth) / (half-width / 1.96).
Against bench_model_coverage.py's `subset` row (the planted shapes, which the model does not have
exactly), the difference is what the model's misfit costs, not its inference.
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
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from flexflip_cli.model.band import Frame, Observations, fit_posterior, probability, weighted_quantile  # noqa: E402
from tests.model_coverage import FAMILIES, planted  # noqa: E402


def one(s: int) -> list[dict[str, object]]:
    family = FAMILIES[s % len(FAMILIES)]
    truth, df = planted("full", family, 1000 + s)
    xs, zs, ts = (np.asarray(a, float) for a in (truth.x_mm, truth.z_mm, truth.theta_deg))
    frame = Frame.from_axes(xs, zs, ts, x_shape="smooth")
    rng = np.random.default_rng(s)
    full = Observations.from_trials(df.x_mm.values, df.z_mm.values, df.theta_deg.values, df.success.values)
    beta = fit_posterior(frame, full, rng).map_beta
    x, z, t = (np.repeat(a.ravel(), truth.repeats) for a in np.meshgrid(xs, zs, ts, indexing="ij"))
    pick = np.sort(rng.choice(x.size, int(rng.integers(300, 1201)), replace=False))
    x, z, t = x[pick], z[pick], t[pick]
    p = probability(beta, frame, frame.powers(x), z - frame.z_mid_mm, t)[0]
    y = (rng.random(x.size) < p).astype(float)
    post = fit_posterior(frame, Observations.from_trials(x, z, t, y), rng)
    rows = []
    for name, j in (("slope", 0), ("theta_mid", 1)):  # β = [slope, θ at mid-z, ...]
        lo, hi = weighted_quantile(post.beta[:, j], post.weight, np.array([0.025, 0.975]))
        est = float(post.weight @ post.beta[:, j])
        rows.append({"set": s, "family": family, "trials": x.size, "target": name,
                     "covered": float(lo <= beta[j] <= hi), "z": (est - beta[j]) / (0.5 * (hi - lo) / 1.96)})
    return rows


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=80)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = pd.DataFrame([r for s in range(args.sets) for r in one(s)])
    g = rows.groupby("target", sort=False)
    out = "\n".join(f"{name}: {len(r)} subsets (median {r.trials.median():.0f} trials), covered "
                    f"{100 * r.covered.mean():.1f} %, error SD {r.z.std():.2f}" for name, r in g)
    out += f"\n({time.perf_counter() - t0:.0f} s)"
    print(out)
    return out


@pytest.mark.benchmark
def test_model_self_coverage():
    main(["--sets", "80"])


if __name__ == "__main__":
    main()
