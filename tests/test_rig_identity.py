"""Rig identity on trial rows (SQLite journal), and `fit --by rig` on planted rigs."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2_contingency

from flexflip_cli import sweeps
from flexflip_cli.analysis.load import load_trials
from flexflip_cli.analysis.rigs import cmh_test, compare_rigs, holm
from flexflip_cli.profile import load_profile
from flexflip_cli.store import RIG_COLUMNS, profile_hash
from tests.helpers import invoke, small_grid


def test_every_row_of_a_sqlite_run_names_its_rig(tmp_path):
    prof = load_profile()
    store = sweeps.create_run(tmp_path / "run", prof, small_grid(1), "random", 0)
    sweeps.run_stored(store, prof)
    df = load_trials(tmp_path / "run")
    assert set(df["rig_profile"]) == {"mock"}
    assert set(df["rig_profile_hash"]) == {profile_hash(prof.data)}
    assert df["rig_host"].notna().all()


def test_a_run_from_before_rig_columns_is_read_and_resumed(tmp_path):
    prof = load_profile()
    store = sweeps.create_run(tmp_path / "run", prof, small_grid(1), "random", 0)
    store.close()
    conn = sqlite3.connect(tmp_path / "run" / "trials.sqlite")
    for column in RIG_COLUMNS:
        conn.execute(f"ALTER TABLE trials DROP COLUMN {column}")
    conn.commit()
    conn.close()
    old = load_trials(tmp_path / "run")
    assert "rig_profile" not in old.columns and len(old) == 0
    store, prof = sweeps.open_run(tmp_path / "run")
    sweeps.run_stored(store, prof)
    df = load_trials(tmp_path / "run")
    assert len(df) == small_grid(1).n_trials and set(df["rig_profile"]) == {"mock"}
    r = invoke("fit", str(tmp_path / "run"), "--by", "rig")
    assert r.exit_code == 0 and "only one rig" in r.output


def test_profile_hash_tells_profiles_apart():
    a = load_profile().data
    b = {**a, "runner": {**a["runner"], "max_retries": a["runner"]["max_retries"] + 1}}
    assert profile_hash(a) == profile_hash(json.loads(json.dumps(a)))
    assert profile_hash(a) != profile_hash(b)


# --- the comparison ------------------------------------------------------------------------


@given(st.lists(st.tuples(st.integers(0, 8), st.integers(0, 8), st.integers(0, 8), st.integers(0, 8)),
                min_size=1, max_size=1))
@settings(max_examples=60, deadline=None)
def test_cmh_of_one_stratum_is_pearsons_chi2_times_n_minus_1_over_n(cells):
    (a, b, c, d), = cells
    n = a + b + c + d
    table = np.array([[a, b], [c, d]])
    if n < 2 or (table.sum(axis=0) == 0).any() or (table.sum(axis=1) == 0).any():
        return
    stat, _, _ = cmh_test([a], [b], [c], [d], correction=False)
    pearson = chi2_contingency(table, correction=False)[0]
    assert stat == pytest.approx(pearson * (n - 1) / n, rel=1e-9, abs=1e-12)


def test_holm_matches_its_definition():
    p = [0.01, 0.04, 0.03, 0.2]
    # sorted: 0.01*4=0.04, 0.03*3=0.09, 0.04*2=0.08 -> running max 0.09, 0.2*1 -> 0.2
    assert holm(p) == pytest.approx([0.04, 0.09, 0.09, 0.2])


def planted_rigs(rates: dict[str, float], seed: int, n_configs: int = 60, repeats: int = 5) -> pd.DataFrame:
    """Rigs that share configurations; each config has its own base rate, each rig a shift in log-odds."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-2.0, 2.0, n_configs)
    rows = []
    for rig, shift in rates.items():
        p = 1.0 / (1.0 + np.exp(-(base + shift)))
        for i in range(n_configs):
            for _ in range(repeats):
                y = int(rng.random() < p[i])
                rows.append({"x_mm": 40.0 + i % 6 * 10, "z_mm": 116.0 + i // 6, "theta_deg": 5.0, "success": y,
                             "outcome": "success" if y else "failure", "rig_profile": rig, "rig_host": "lab",
                             "rig_profile_hash": rig * 2})
    return pd.DataFrame(rows)


def test_rigs_that_differ_are_reported():
    df = planted_rigs({"rigA": 0.0, "rigB": 0.0, "rigC": 1.5}, seed=1)
    cmp = compare_rigs(df)
    differ = {(p.a, p.b) for p in cmp.pairs if p.differ}
    assert ("rigA@lab", "rigC@lab") in differ and ("rigB@lab", "rigC@lab") in differ
    assert len(cmp.warnings) == len(differ)
    assert cmp.n_shared_configs == 60


def test_identical_rigs_rarely_raise_a_warning():
    # The test's family-wise false-alarm rate is at most alpha (0.05); allow sampling slack.
    alarms = sum(bool(compare_rigs(planted_rigs({"rigA": 0.0, "rigB": 0.0, "rigC": 0.0}, seed=s)).warnings)
                 for s in range(60))
    assert alarms <= 8


def test_config_mix_is_not_taken_for_a_rig_difference():
    """Two equal rigs, one of which ran mostly easy configurations: raw rates differ, CMH does not."""
    rng = np.random.default_rng(5)
    rows = []
    for i in range(40):
        p = 0.9 if i < 20 else 0.1
        for rig, n in (("easy", 9 if i < 20 else 1), ("hard", 1 if i < 20 else 9)):
            for _ in range(n):
                y = int(rng.random() < p)
                rows.append({"x_mm": float(i), "z_mm": 120.0, "theta_deg": 0.0, "success": y,
                             "outcome": "success" if y else "failure", "rig_profile": rig, "rig_host": "h"})
    cmp = compare_rigs(pd.DataFrame(rows))
    rates = {r.rig: r.rate for r in cmp.rigs}
    assert rates["easy@h"] - rates["hard@h"] > 0.5
    assert not cmp.pairs[0].differ


def test_fit_by_rig_on_a_csv_prints_json_and_warns(tmp_path):
    path = tmp_path / "rigs.csv"
    planted_rigs({"rigA": 0.0, "rigB": 2.0}, seed=3).to_csv(path, index=False)
    r = invoke("fit", str(path), "--by", "rig", "--json")
    assert r.exit_code == 0
    out = json.loads(r.stdout)
    assert out["pairs"][0]["differ"] is True and out["test"].startswith("Cochran-Mantel-Haenszel")
    bad = invoke("fit", str(path), "--by", "worker")
    assert bad.exit_code == 2


def test_an_unset_payload_leaves_a_rigs_profile_hash_as_it_was_before_the_keys_existed():
    from flexflip_cli.store import profile_hash
    from flexflip_cli.sweeps import prepare_profile

    data = prepare_profile(None, False).data
    assert data["arm"]["payload_kg"] is None
    before = {**data, "arm": {k: v for k, v in data["arm"].items() if k not in ("payload_kg", "payload_cog_m")}}
    assert profile_hash(data) == profile_hash(before)
    loaded = {**data, "arm": {**data["arm"], "payload_kg": 0.8}}
    assert profile_hash(loaded) != profile_hash(data)
