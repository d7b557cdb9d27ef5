import math
import sqlite3

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexflip_cli import sweeps
from flexflip_cli.errors import HardwareError, Interrupted, StoreError
from flexflip_cli.analysis.methods import fit_law
from flexflip_cli.grid import plan_order
from flexflip_cli.profile import load_profile
from flexflip_cli.rig import build_mock_rig
from flexflip_cli.runner import StopControl
from flexflip_cli.store import RunStore, read_attempts, read_trials
from helpers import PAPER_PROFILE, small_grid, tree


def new_run(path, seed=0, grid=None, order="random", profile=None):
    prof = profile or load_profile()
    return sweeps.create_run(path, prof, grid or small_grid(), order, seed), prof


def test_a_run_journals_every_planned_trial_in_order(tmp_path):
    store, prof = new_run(tmp_path / "run")
    result = sweeps.run_stored(store, prof)
    assert result.status == "finished" and result.done == small_grid().n_trials
    df = read_trials(tmp_path / "run")
    plan = plan_order(small_grid(), "random", 0)
    assert list(df.trial_index) == list(range(len(plan)))
    assert list(zip(df.x_mm, df.z_mm, df.theta_deg)) == [(t.x_mm, t.z_mm, t.theta_deg) for t in plan]
    assert set(df.outcome) <= {"success", "failure"}
    assert (df.success == (df.outcome == "success")).all()
    assert (df.duration_s > 0).all()
    assert df.phase_s.str.contains('"flex"').all()
    assert df.failure_mode[df.outcome == "failure"].isin(["no_contact", "stuck_on_table", "tip_not_pocketed"]).all()


def test_one_commit_per_trial_and_the_trial_in_progress_is_always_marked(tmp_path):
    store, prof = new_run(tmp_path / "run")
    rig = build_mock_rig(prof, 0)
    decide = rig.judge.judge
    marks = []

    def judge_and_look(ctx):
        # Mid-trial, from another connection: the committed journal names this trial.
        with sqlite3.connect(f"file:{tmp_path / 'run' / 'trials.sqlite'}?mode=ro", uri=True) as conn:
            marks.append((ctx.trial_index, dict(conn.execute("SELECT key, value FROM state"))["current_trial"]))
        return decide(ctx)

    rig.judge.judge = judge_and_look
    statements = []
    store.conn.set_trace_callback(statements.append)
    result = sweeps.run_stored(store, prof, rig=rig)
    assert result.done == small_grid().n_trials
    assert all(str(i) == mark for i, mark in marks) and len(marks) == result.done
    commits = sum(1 for q in statements if q.strip().upper() == "COMMIT")
    assert commits <= result.done + 3  # + the session's start, its first trial's mark, its end


def test_a_created_runs_plan_is_the_one_its_journal_gives_back(tmp_path):
    # The store keeps the plan it wrote; it must be what reading the plan table gives, types
    # included, also after a batch of trials made with ints, a numpy float and an int flag.
    from flexflip_cli.grid import PlannedTrial

    prof = load_profile()
    trials, manifest = sweeps.plan_run(prof, small_grid(), "random", 3)
    store = RunStore.create(tmp_path / "run", manifest, trials, sync="normal")
    n = len(trials)
    batch = [PlannedTrial(n + k, k, 0, 60 + k, np.float64(127), 3, batch=1, sentinel=k % 2)
             for k in range(3)]
    store.append_batch(1, batch, {"why": "test"})
    kept = store.plan()
    store.close()
    reread = RunStore.open(tmp_path / "run", sync="normal")
    try:
        again = reread.plan()
    finally:
        reread.close()
    assert kept == again and len(kept) == n + 3
    assert [[type(v) for v in vars(t).values()] for t in kept] == [[type(v) for v in vars(t).values()] for t in again]


def test_out_is_never_overwritten(tmp_path):
    store, prof = new_run(tmp_path / "run")
    store.close()
    before = (tmp_path / "run" / "trials.sqlite").read_bytes()
    with pytest.raises(StoreError, match="already holds a run"):
        new_run(tmp_path / "run")
    assert (tmp_path / "run" / "trials.sqlite").read_bytes() == before
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("x")
    with pytest.raises(StoreError, match="not empty"):
        new_run(tmp_path / "full")
    assert tree(tmp_path / "full") == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_one_sweep_per_run(tmp_path):
    store, _ = new_run(tmp_path / "run")
    with pytest.raises(StoreError, match="in use"):
        RunStore.open(tmp_path / "run")
    store.close()


def test_resume_after_a_stop_equals_an_uninterrupted_run(tmp_path):
    store, prof = new_run(tmp_path / "whole", seed=4)
    sweeps.run_stored(store, prof)
    store, prof = new_run(tmp_path / "parts", seed=4)
    control = StopControl(notify=lambda m: None)

    def stop_after_10(p):
        if p.done >= 10:
            control.request_stop()

    first = sweeps.run_stored(store, prof, control=control, on_progress=stop_after_10)
    assert first.status == "stopped" and first.done == 10
    store, prof = sweeps.open_run(tmp_path / "parts")
    assert sweeps.run_stored(store, prof).status == "finished"
    whole, parts = read_trials(tmp_path / "whole"), read_trials(tmp_path / "parts")
    cols = ["trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome", "failure_mode"]
    assert whole[cols].equals(parts[cols])


def _spy_rig(prof, seed, rates):
    """A mock rig whose every fault is checked: arm stopped and both channels vented after it."""
    rig = build_mock_rig(prof, seed, fault_rates=rates)
    original = rig.make_safe
    seen = []

    def make_safe():
        problems = original()
        seen.append((rig.arm.moving, rig.regulators.vented))
        return problems

    rig.make_safe = make_safe
    return rig, seen


def test_faults_are_recorded_retried_and_never_failures(tmp_path):
    prof = load_profile()
    rates = {"serial_timeout": 0.03, "dropped_frame": 0.03, "tag_lost": 0.03, "rtde_drop": 0.02}
    store, _ = new_run(tmp_path / "faulty", seed=2)
    rig, seen = _spy_rig(prof, 2, rates)
    result = sweeps.run_stored(store, prof, rig=rig)
    assert result.status == "finished"
    attempts = read_attempts(tmp_path / "faulty")
    assert len(attempts) > 5 and set(attempts.outcome) == {"fault"}
    assert len(seen) >= len(attempts) and all(not moving and vented for moving, vented in seen)
    df = read_trials(tmp_path / "faulty")
    assert len(df) == small_grid().n_trials and df.trial_index.is_unique
    # The same run without faults decides every trial the same way: faults cost time, not data.
    store, _ = new_run(tmp_path / "clean", seed=2)
    sweeps.run_stored(store, prof)
    clean = read_trials(tmp_path / "clean")
    judged = df[df.outcome != "fault"]
    assert (judged.outcome.values == clean.set_index("trial_index").loc[judged.trial_index].outcome.values).all()
    a = fit_law(df, n_boot=100)  # fault rows included: the fit must ignore them
    b = fit_law(clean[clean.trial_index.isin(judged.trial_index)], n_boot=100)
    assert a == b


def test_consecutive_faults_abort_with_the_rig_safe_and_the_run_resumable(tmp_path):
    prof = load_profile()
    store, _ = new_run(tmp_path / "dead", seed=1)
    rig, seen = _spy_rig(prof, 1, {"serial_disconnect": 1.0})
    with pytest.raises(HardwareError, match="consecutive faults"):
        sweeps.run_stored(store, prof, rig=rig)
    assert seen and all(not moving and vented for moving, vented in seen)
    assert len(read_trials(tmp_path / "dead")) <= 2
    store, prof = sweeps.open_run(tmp_path / "dead")
    assert sweeps.run_stored(store, prof).status == "finished"
    assert len(read_trials(tmp_path / "dead")) == small_grid().n_trials


def test_protective_stop_stops_the_sweep(tmp_path):
    prof = load_profile()
    store, _ = new_run(tmp_path / "pstop", seed=1)
    rig, seen = _spy_rig(prof, 1, {"protective_stop": 0.2})
    with pytest.raises(HardwareError, match="protective stop"):
        sweeps.run_stored(store, prof, rig=rig)
    assert seen[-1] == (False, True)
    conn = sqlite3.connect(tmp_path / "pstop" / "trials.sqlite")
    assert conn.execute("SELECT value FROM state WHERE key='status'").fetchone()[0] == "aborted"


def test_second_interrupt_stops_now_and_records_aborted(tmp_path):
    prof = load_profile()
    store, _ = new_run(tmp_path / "int", seed=1)
    rig = build_mock_rig(prof, 1)
    control = StopControl(notify=lambda m: None)
    real_judge = rig.judge.judge

    def judge(ctx):
        if ctx.trial_index == 7:
            control.request_stop()
            control.request_abort()  # the second Ctrl-C arrives mid-trial
        return real_judge(ctx)

    rig.judge.judge = judge
    with pytest.raises(Interrupted):
        sweeps.run_stored(store, prof, rig=rig, control=control)
    assert rig.regulators.vented and not rig.arm.moving
    att = read_attempts(tmp_path / "int")
    assert list(att.outcome) == ["aborted"] and list(att.trial_index) == [7]
    assert list(read_trials(tmp_path / "int").trial_index) == list(range(7))


def test_limits_are_checked_before_anything_moves(tmp_path):
    import tomllib

    from flexflip_cli.errors import SafetyError
    from flexflip_cli.profile import parse_profile
    from helpers import MOCK_PROFILE

    d = tomllib.loads(MOCK_PROFILE.read_text())
    d["safety"]["min_tcp_height_mm"] = 125.0
    prof = parse_profile(d)
    with pytest.raises(SafetyError, match="below the minimum"):
        new_run(tmp_path / "low", profile=prof)
    assert not (tmp_path / "low").exists()


def test_surrogate_band_matches_the_paper():
    from flexflip_cli.backends.surrogate import SurrogateOutcome

    m = SurrogateOutcome.from_mapping(load_profile().section("surrogate"))
    z = np.arange(116, 136)
    law = -0.90 * z + 120.5
    assert np.all(np.abs((m.slope_deg_per_mm * z + m.intercept_deg) - law) < 1.0)
    assert m.width_deg(60) == m.width_deg(50) == m.width_deg(70) > 2 * m.width_deg(40) > 2 * m.width_deg(30)
    rng = np.random.default_rng(0)
    assert m.decide(60, 135, 12, rng).failure_mode == "no_contact"
    assert m.decide(60, 116, 0, rng).failure_mode == "stuck_on_table"
    from collections import Counter

    modes = Counter(m.decide(80, 127, m.slope_deg_per_mm * 127 + m.intercept_deg, rng).failure_mode for _ in range(400))
    del modes[None]
    assert modes.most_common(1)[0][0] == "tip_not_pocketed"


@given(x=st.floats(0, 150), z=st.floats(80, 180), theta=st.floats(-30, 40),
       slope=st.floats(-2, 0), peak=st.floats(0, 1), width=st.floats(0.1, 5), sharp=st.floats(0.1, 20))
def test_the_surrogates_one_trial_arithmetic_is_its_vectorised_law(x, z, theta, slope, peak, width, sharp):
    from flexflip_cli.backends.surrogate import SurrogateOutcome

    m = SurrogateOutcome(slope_deg_per_mm=slope, peak_success=peak, half_width_deg=width, edge_sharpness=sharp)
    d, band, pocket = m.trial_probabilities(x, z, theta)
    assert d == pytest.approx(theta - (slope * z + m.intercept_deg), abs=1e-9)
    assert band == pytest.approx(float(m.band_probability(x, z, theta)), rel=1e-12, abs=1e-300)
    assert pocket == pytest.approx(float(m.pocket_probability(x)), rel=1e-12, abs=1e-300)


def test_the_rig_time_estimate_is_the_sum_of_its_trials_and_matches_a_mock_sweep(tmp_path):
    from flexflip_cli.runner import estimate_rig_time

    prof = load_profile(PAPER_PROFILE)  # real geometry and timing: moves of unequal length
    grid = small_grid(repeats=3)
    plan = plan_order(grid, "random", 4)
    assert prof.section("runner")["relocalize_every"] == 1
    estimate = estimate_rig_time(prof, plan)
    # One safe-start move to the observe pose per sweep, then each trial on its own.
    safe_start_s = 2 * estimate_rig_time(prof, plan[:1]) - estimate_rig_time(prof, plan[:1] * 2)
    assert safe_start_s == pytest.approx(prof.section("timing")["move_overhead_s"])
    one_by_one = [estimate_rig_time(prof, [t]) - safe_start_s for t in plan]
    assert estimate == pytest.approx(safe_start_s + sum(one_by_one), rel=1e-12)
    assert len({round(v, 6) for v in one_by_one}) > 1  # the moves do differ between configurations
    store, prof = new_run(tmp_path / "run", seed=4, grid=grid, profile=prof.as_dry_run())
    result = sweeps.run_stored(store, prof)
    # What plan says is what the mock sweep takes (the localizer's jitter moves the arm a little).
    assert result.rig_time_s == pytest.approx(estimate, abs=0.5)


def test_the_rig_time_estimate_counts_one_localization_per_relocalize_every_trials(tmp_path):
    from flexflip_cli.runner import estimate_rig_time

    base = load_profile(PAPER_PROFILE)
    text = PAPER_PROFILE.read_text()
    assert text.count("relocalize_every = 1") == 1
    every3 = tmp_path / "every3.toml"
    every3.write_text(text.replace("relocalize_every = 1", "relocalize_every = 3"))
    prof = load_profile(every3)
    plan = plan_order(small_grid(repeats=3), "random", 4)
    saved = (len(plan) - math.ceil(len(plan) / 3)) * base.section("timing")["localize_s"]
    assert estimate_rig_time(prof, plan) == pytest.approx(estimate_rig_time(base, plan) - saved, rel=1e-12)
    store, prof = new_run(tmp_path / "run", seed=4, grid=small_grid(repeats=3), profile=prof.as_dry_run())
    assert sweeps.run_stored(store, prof).rig_time_s == pytest.approx(estimate_rig_time(prof, plan), abs=0.5)


def test_a_signal_during_make_safe_waits_until_the_rig_is_safe():
    """Ctrl-C pressed while the arm is being stopped cannot cut the stop or the vent short."""
    import os
    import signal
    import time

    rig = build_mock_rig(load_profile(None), seed=0)
    control = StopControl(notify=lambda m: None)
    control.stop_requested = True  # the first Ctrl-C came earlier: the next one stops now
    events = []
    real_stop, real_vent = rig.arm.stop, rig.regulators.vent

    def stop_pressed_mid_way():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler would run here if the signal were not held
        real_stop()
        events.append("arm stopped")

    def vent():
        real_vent()
        events.append("vented")

    rig.arm.stop, rig.regulators.vent = stop_pressed_mid_way, vent
    with control.installed():
        with pytest.raises(Interrupted):
            rig.make_safe()
            events.append("after make_safe")  # the held signal is delivered before this line
    assert events == ["arm stopped", "vented"]
    assert control.abort_requested


def test_a_further_signal_while_already_stopping_is_only_noted():
    notes = []
    control = StopControl(notify=notes.append)
    control.stop_requested = True
    with pytest.raises(Interrupted):
        control.request_abort()
    control.request_abort()  # does not raise again: the safing after the first must finish
    assert notes and "already stopping" in notes[-1]


@given(st.integers(0, 2**70), st.integers(0, 2**40))
def test_the_mock_judges_per_trial_stream_is_numpys_default_rng_of_seed_and_trial(seed, trial_index):
    from flexflip_cli.backends.mock import trial_rng

    ours, numpys = trial_rng(seed, trial_index), np.random.default_rng([seed, trial_index])
    assert ours.normal(0.0, 1.0, 3).tolist() == numpys.normal(0.0, 1.0, 3).tolist()
    assert ours.random(3).tolist() == numpys.random(3).tolist()


@given(st.one_of(st.integers(0, 2**32 - 1), st.integers(2**32, 2**70)),
       st.lists(st.one_of(st.integers(0, 5000), st.integers(2**32 - 3000, 2**32 + 5), st.integers(0, 2**40)),
                min_size=1, max_size=12))
def test_the_mock_judges_reused_generator_gives_each_trial_numpys_stream(seed, trial_indices):
    # Any order of trial indices (a resumed run, retried faults, block edges, indices past the
    # 32-bit words the block hash handles): each draw is numpy's own for (seed, trial index).
    from flexflip_cli.backends.mock import TrialStreams

    streams = TrialStreams(seed)
    for trial_index in trial_indices:
        ours, numpys = streams.rng(trial_index), np.random.default_rng([seed, trial_index])
        assert ours.normal(0.0, 0.3, 2).tolist() == numpys.normal(0.0, 0.3, 2).tolist()
        assert [ours.random(), ours.random()] == [numpys.random(), numpys.random()]


@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 8))
def test_the_block_hash_of_the_trial_seeds_is_numpys_seed_sequence(seed, first):
    from flexflip_cli.backends.mock import pcg64_states

    for k, (state, inc) in enumerate(pcg64_states(seed, first, 8)):
        expected = np.random.PCG64(np.random.SeedSequence([seed, first + k])).state["state"]
        assert (state, inc) == (expected["state"], expected["inc"])


@given(st.integers(0, 2**63 - 1), st.floats(0.0, 10.0), st.integers(1, 40), st.integers(1, 120))
def test_the_mock_devices_block_draws_are_numpys_draws_one_by_one(seed, scale, block, n):
    from flexflip_cli.backends.mock import StandardNormals

    normals, numpys = StandardNormals(np.random.default_rng([seed, 0x10C]), block), np.random.default_rng([seed, 0x10C])
    assert [0.0 + scale * normals.draw() for _ in range(n)] == [numpys.normal(0.0, scale) for _ in range(n)]


@given(st.dictionaries(
    st.one_of(st.text(max_size=6), st.sampled_from(["localize", "move", "a%sb", "%%", 'q"\\', "é\n"]), st.integers(0, 3)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e308, 1e308), st.integers(-5, 5),
              st.booleans(), st.none(), st.just(np.float64(0.25)), st.lists(st.floats(0, 1), max_size=2)),
    max_size=7))
def test_a_trial_rows_json_is_the_encoders_text(d):
    import json

    from flexflip_cli.store import _EVIDENCE_JSON, _PHASES_JSON, flat_json

    for encoder in (_PHASES_JSON, _EVIDENCE_JSON):
        assert flat_json(d, encoder) == encoder.encode(d)
        assert flat_json(d, encoder) == flat_json(dict(d), encoder)  # from the template, once made
    assert flat_json(d) == json.dumps(d)


@given(st.one_of(st.floats(), st.floats(-1e4, 1e4), st.floats(-1e-3, 1e-3),
                 st.integers(-10**7, 10**7).map(lambda k: k / 2e4)), st.integers(0, 6))
def test_formatting_to_n_decimals_gives_the_float_round_gives(x, n):
    # The runner and the mock devices round a trial's numbers as float(f"{x:.nf}"): the same
    # correctly rounded decimal as round(x, n) (halves to even included), the same float.
    ours = float(f"{x:.{n}f}")
    if x != x:
        assert ours != ours
        return
    assert ours == round(x, n) and np.signbit(ours) == np.signbit(round(x, n))


def test_critical_sections_hold_an_immediate_stop_until_the_outermost_ends_cleanly():
    control = StopControl(notify=lambda msg: None)
    reached = []
    with pytest.raises(Interrupted):
        with control.critical():
            with control.critical():
                control.request_abort()  # held: a journal write is in progress
            reached.append("inner block ended")  # the inner end does not act on it
    assert reached == ["inner block ended"]
    control = StopControl(notify=lambda msg: None)
    with pytest.raises(ZeroDivisionError):  # an error leaving the block is not replaced by the stop
        with control.critical():
            control.request_abort()
            1 / 0
