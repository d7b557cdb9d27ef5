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
