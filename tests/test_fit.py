import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexflip_cli.errors import InputError
from flexflip_cli.analysis.xrule import x_interval_from_counts
from flexflip_cli.analysis.load import load_trials
from flexflip_cli.analysis.methods import fit_law


def x_interval(per_x, fraction):
    xs = sorted(per_x)
    lo, hi = x_interval_from_counts(np.array([per_x[x] for x in xs]), fraction)
    return None if lo < 0 else (xs[int(lo)], xs[int(hi)])


def planted(slope, intercept, xs_good, seed, repeats=5):
    """Trials where success is certain on θ = slope·z + intercept ± 1 for x in xs_good."""
    rng = np.random.default_rng(seed)
    rows = []
    for x in range(30, 91, 10):
        for z in range(116, 136):
            for th in range(-8, 25):  # wide enough that the band is never clipped
                good = abs(th - (slope * z + intercept)) <= 1.0 + (x in xs_good)
                for r in range(repeats):
                    s = int(rng.random() < (0.95 if good else 0.05))
                    rows.append(dict(x_mm=x, z_mm=z, theta_deg=th, success=s, outcome="success" if s else "failure"))
    return pd.DataFrame(rows)


@settings(max_examples=15, deadline=None)
@given(st.floats(-1.2, -0.6), st.integers(0, 10**6))
def test_recovers_a_planted_law_and_interval(slope, seed):
    intercept = 6.0 - slope * 126.0
    df = planted(slope, intercept, {50, 60, 70}, seed)
    fit = fit_law(df, n_boot=0)
    assert fit.slope_deg_per_mm == pytest.approx(slope, abs=0.12)
    assert fit.theta_hat_deg(126.0) == pytest.approx(6.0, abs=0.6)
    assert fit.x_interval_mm == (50.0, 70.0)


def test_csv_from_elsewhere_with_faults_ignored(tmp_path):
    df = planted(-0.9, 120.5, {50, 60, 70}, 1)
    clean = fit_law(df, n_boot=50)
    noisy = df.copy()
    faults = noisy.sample(400, random_state=0).assign(outcome="fault", success=np.nan)
    aborted = noisy.sample(50, random_state=1).assign(outcome="aborted", success=1)
    mixed = pd.concat([noisy, faults, aborted]).sample(frac=1, random_state=2)
    mixed["success"] = mixed["success"].map({1: "true", 0: "false"}).fillna("")
    path = tmp_path / "elsewhere.csv"
    mixed[["x_mm", "z_mm", "theta_deg", "success", "outcome"]].to_csv(path, index=False)
    fit = fit_law(load_trials(path), n_boot=50)
    assert fit == clean and fit.n_trials == len(df)


def test_bad_csv_inputs(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("x_mm,z_mm,success\n1,2,1\n")
    with pytest.raises(InputError, match="theta_deg"):
        load_trials(p)
    with pytest.raises(InputError):
        load_trials(tmp_path / "none.csv")
    p.write_text("x_mm,z_mm,theta_deg,success\n1,2,3,maybe\n")
    with pytest.raises(InputError, match="success"):
        fit_law(load_trials(p))


def test_x_interval_rule():
    assert x_interval({30: 1, 40: 5, 50: 9, 60: 10, 70: 8, 80: 2}, 0.8) == (50, 70)
    assert x_interval({30: 10, 40: 1, 50: 10, 60: 1, 70: 10}, 0.8) == (30, 30)  # contiguous; first tie
    assert x_interval({30: 0, 40: 0}, 0.8) is None
