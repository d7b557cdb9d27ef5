"""Coverage and time of `flexflip calibrate-model` over planted runs.

Each seed: a mechanics dry run of data/planted_hand.toml (the paper's grid, 9100 trials) through
the CLI, then `calibrate-model --json` from hardware_profiles/paper_ur10.toml. Prints, per fitted
parameter, how often the 95 % interval held the planted value, the mean interval width and the
mean estimate; how often the goodness-of-fit bootstrap p was below 0.05; and the wall time of a fit
against the wall time of the sweep that made its run (the same machine, the same moment).

Run: python tests/benchmarks/bench_calibrate.py [--seeds 1-8] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT / "tests")]
from make_example_data import PLANTED_HAND  # noqa: E402


def flexflip(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "flexflip_cli", *map(str, args)], capture_output=True, text=True,
                          env=env, check=True)


def seeds_of(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-8", help="e.g. 1-8 or 1,3,5")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs and profiles here")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-calibrate-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in seeds_of(args.seeds):
        run, out = work / f"planted{seed}", work / f"calibrated{seed}.toml"
        t0 = time.monotonic()
        if not run.exists():
            flexflip("sweep", "--profile", ROOT / "data" / "planted_hand.toml", "--dry-run", "--outcome-model", "mechanics",
                     "--seed", seed, "--out", run, "--no-progress")
        t_sweep = time.monotonic() - t0
        t0 = time.monotonic()
        doc = json.loads(flexflip("calibrate-model", run, "--profile", ROOT / "hardware_profiles" / "paper_ur10.toml",
                                  "--out", out, "--force", "--json").stdout)
        t_fit = time.monotonic() - t0
        rows.append((seed, doc, t_sweep, t_fit))
        inside = "".join("+" if doc["ci95"][k][0] <= v <= doc["ci95"][k][1] else "-" for k, v in PLANTED_HAND.items())
        print(f"seed {seed:3d}  inside {inside}  gof p {doc['gof']['p_deviance_bootstrap']:.3f}  "
              f"fit {t_fit:6.1f} s  sweep {t_sweep:6.1f} s", flush=True)
    n = len(rows)
    print(f"\n{n} planted runs; truth: {PLANTED_HAND}")
    print(f"{'parameter':<20}{'planted':>9}{'mean fit':>10}{'coverage':>10}{'mean width':>12}")
    for key, value in PLANTED_HAND.items():
        est = np.array([d["params"][key] for _, d, _, _ in rows])
        ci = np.array([d["ci95"][key] for _, d, _, _ in rows], dtype=float)
        cover = np.mean((ci[:, 0] <= value) & (value <= ci[:, 1]))
        print(f"{key:<20}{value:>9g}{est.mean():>10.3f}{100 * cover:>9.0f} %{np.mean(ci[:, 1] - ci[:, 0]):>12.3f}")
    rejected = np.mean([d["gof"]["p_deviance_bootstrap"] < 0.05 for _, d, _, _ in rows])
    print(f"goodness of fit rejected at 5 %: {100 * rejected:.0f} % of runs")
    fits = np.array([r[3] for r in rows])
    swept = np.array([r[2] for r in rows])
    made = swept > 1.0  # runs kept from an earlier call were not swept now
    ratio = f", {np.median(fits[made] / swept[made]):.2f}× the sweep of its run" if made.any() else ""
    print(f"fit time {np.median(fits):.1f} s (median){ratio}")


if __name__ == "__main__":
    main()
