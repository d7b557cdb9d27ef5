"""The band model's 95 % intervals against planted truths, on each kind of design the tool makes.

A quick version of tests/benchmarks/bench_model_coverage.py (the table README quotes): a few
planted data sets per design from tests/planted.py (a generator written apart from the model).
"""

import numpy as np
import pytest

from tests.model_coverage import FAMILIES, study


@pytest.mark.slow
@pytest.mark.parametrize("design", ["full", "subset", "sparse"])
def test_intervals_hold_the_planted_line_on_a_design(design):
    rows = study((design,), FAMILIES, n_sets=2, first_seed=100)
    covered = np.concatenate([rows["slope_covered"], rows["mid_covered"]])
    # 16 intervals at a true 95 %: 12 or fewer hold the truth with probability < 0.7 %.
    assert covered.sum() >= 13, rows[["family", "seed", "slope_z", "mid_z"]].to_string()
    # Standardised errors of a calibrated interval are about N(0, 1): none far out.
    z = np.concatenate([rows["slope_z"], rows["mid_z"]])
    assert np.all(np.abs(z) < 4.5), rows[["family", "seed", "slope_z", "mid_z"]].to_string()


@pytest.mark.slow
def test_intervals_hold_the_planted_line_on_adaptive_runs():
    rows = study(("adaptive",), FAMILIES, n_sets=1, first_seed=100)
    covered = np.concatenate([rows["slope_covered"], rows["mid_covered"]])
    # 8 intervals at a true 95 %: 5 or fewer hold the truth with probability < 0.1 %.
    assert covered.sum() >= 6, rows[["family", "seed", "slope_z", "mid_z", "n_trials"]].to_string()
    assert rows["n_trials"].max() <= 1820
