import sqlite3
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexflip_cli.analysis.load import counted_trials, load_trials
from flexflip_cli.errors import InputError
from tests.synthetic import make_band_trials


def test_csv_with_text_booleans_and_no_outcome(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("x_mm,z_mm,theta_deg,success\n50,120,3,TRUE\n50,120,3,false\n50,121,3,\n")
    df = load_trials(path)
    assert df["success"].tolist()[:2] == [1.0, 0.0]
    assert list(df["outcome"]) == ["success", "failure", "excluded"]
    assert len(counted_trials(df)) == 2


def test_run_directory_reads_the_journal(tmp_path: Path) -> None:
    trials = make_band_trials(0, fault_fraction=0.1).head(200)
    with sqlite3.connect(tmp_path / "trials.sqlite") as conn:
        trials.to_sql("trials", conn, index=False)
    df = load_trials(tmp_path)
    assert len(df) == 200
    assert len(counted_trials(df)) == int(trials["success"].notna().sum())


@pytest.mark.parametrize("content, message", [
    ("x_mm,z_mm,success\n1,2,1\n", "lacks the column"),
    ("x_mm,z_mm,theta_deg,success\n1,2,3,maybe\n", "holds 'maybe'"),
    ("x_mm,z_mm,theta_deg,success\n1,2,3,2\n", "expected 0/1"),
])
def test_bad_csv_is_an_input_error(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(InputError, match=message) as info:
        load_trials(path)
    assert "\n" not in str(info.value)


def test_missing_path_and_non_run_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        load_trials(tmp_path / "nope")
    with pytest.raises(InputError, match="not a run directory"):
        load_trials(tmp_path)
    (tmp_path / "trials.sqlite").write_bytes(b"not a database at all, really" * 10)
    with pytest.raises(InputError, match="cannot read"):
        load_trials(tmp_path)


def test_bool_column_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "b.csv"
    pd.DataFrame({"x_mm": [1, 1], "z_mm": [2, 2], "theta_deg": [3, 3],
                  "success": [True, False]}).to_csv(path, index=False)
    assert load_trials(path)["success"].tolist() == [1.0, 0.0]


TRUE_WORDS, FALSE_WORDS = ("1", "true", "t", "yes", "y", "success"), ("0", "false", "f", "no", "n", "failure")


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(TRUE_WORDS + FALSE_WORDS + ("",)), st.booleans(), st.booleans()),
                min_size=1, max_size=40))
def test_text_success_values_decode_one_by_one_as_written(tmp_path: Path, cells) -> None:
    """Each cell, in any case and with spaces around it, means what its word means; blank: none."""
    texts = [(w.upper() if upper else w) + (" " if pad else "") for w, upper, pad in cells]
    path = tmp_path / "words.csv"
    pd.DataFrame({"x_mm": 50.0, "z_mm": 120.0, "theta_deg": 3.0, "success": texts}).to_csv(path, index=False)
    df = load_trials(path)
    expected = [1.0 if w in TRUE_WORDS else 0.0 if w in FALSE_WORDS else None for w, _, _ in cells]
    got = [None if pd.isna(v) else v for v in df["success"]]
    assert got == expected  # also when the column reads as numbers (only 0, 1 and blanks)
    assert list(df["outcome"]) == ["success" if e == 1.0 else "failure" if e == 0.0 else "excluded" for e in expected]
