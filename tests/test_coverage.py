"""Coverage, the fast version: 95 % intervals over 50 planted data sets hold the truth.

The full study (≥ 200 data sets per family, the table README shows) is
tests/benchmarks/bench_coverage.py; both run tests/coverage.py on truths from tests/planted.py.
"""

import numpy as np
import pytest

from tests.coverage import study, summary
from tests.planted import FAMILIES, MODEL_HOLDS

SETS_PER_FAMILY = 10


@pytest.mark.slow
def test_intervals_cover_the_planted_truth_where_the_model_holds() -> None:
    families = tuple(f for f in FAMILIES if MODEL_HOLDS[f])
    rows = study(families, n_sets=SETS_PER_FAMILY, n_draws=150)
    assert len(rows) >= 50
    print("\n" + summary(rows).round(3).T.to_string())
    # With 50 sets at a true 95 %, pooled coverage below 88 % happens by chance < 1 % of the time.
    for column in ("band_slope", "band_intercept", "band_mid", "thr_slope", "thr_mid"):
        assert rows[column].mean() >= 0.88, column
    # The threshold interval always holds its own estimate, and is rarely refused.
    assert rows["thr_contains_estimate"].dropna().eq(1.0).all()
    assert rows["thr_null"].mean() <= 0.1
    # Intervals are not bought with width: the slope's is a few hundredths of a deg/mm.
    assert np.nanmedian(rows["band_slope_width"]) < 0.12
    # No family fails outright.
    per_family = rows.groupby("family")["band_slope"].mean()
    assert per_family.min() >= 0.7, per_family.to_dict()


@pytest.mark.slow
def test_threshold_intervals_cover_on_runs_that_test_part_of_the_grid() -> None:
    """A run that tests a random 40 % of the grid's cells (an adaptive sweep, a partial sweep,
    a CSV): the band model's draws are then a column selection of its draws over the whole
    grid, and the threshold method's 95 % slope interval must still exist and hold the rule's
    estimand (the rule on the planted rates at the tested cells) about as often as it says."""
    import zlib

    from flexflip_cli.analysis.band import band_fit
    from flexflip_cli.analysis.law import count_configs
    from flexflip_cli.analysis.threshold import apply_rule, threshold_fit
    from tests.planted import draw_truth

    covered, refused = [], 0
    for seed in range(24):
        rng = np.random.default_rng([zlib.crc32(b"part of the grid"), seed])
        truth = draw_truth("floor_lapse", rng)
        df = truth.trials(rng)
        key = df["x_mm"] * 1e6 + df["z_mm"] * 1e3 + df["theta_deg"]
        tested = rng.permutation(np.unique(key))[: int(0.4 * key.nunique())]
        configs = count_configs(df[key.isin(tested)])
        band = band_fit(configs, n_draws=200, seed=seed, slope_and_mid_only=True)
        lo, hi = threshold_fit(configs, n_boot=200, seed=seed, band=band).slope_ci95
        if not np.isfinite(lo):
            refused += 1
            continue
        estimand = apply_rule(truth.rate(configs.x_mm, configs.z_mm, configs.theta_deg) >= 0.6,
                              configs, 0.7).slope[0]
        covered.append(lo <= estimand <= hi)
    assert refused <= 2
    # 22+ sets at a true 95 %: fewer than 18 covered happens by chance well under 1 % of the time.
    assert sum(covered) >= 18, (sum(covered), len(covered))
