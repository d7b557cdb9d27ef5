"""The sentinel: planned trials, a Bernoulli CUSUM with a designed false-alarm rate, drift on the mock."""

import json
import math
import sqlite3

import numpy as np
import pytest
from helpers import MOCK_PROFILE, flexflip, tree
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from flexflip_cli import sweeps
from flexflip_cli.analysis.load import counted_trials, load_trials
from flexflip_cli.backends.surrogate import SurrogateOutcome
from flexflip_cli.events import read_events
from flexflip_cli.grid import AxisRange, GridSpec, plan_order
from flexflip_cli.profile import load_profile, parse_profile
from flexflip_cli.sentinel import SentinelMonitor, SentinelSpec, chart_scores, design_chart, insert_sentinels

SENTINEL = (60.0, 127.0, 6.2)
GRID = ["--x", "50:70:10", "--z", "116:135:1", "--theta", "0:12:3", "--repeats", "1"]  # 300 trials


def drift_profile(tmp_path, after=100, peak=0.5, over=100):
    text = MOCK_PROFILE.read_text()
    text = text.replace("# drift_after_trials = 2000", f"drift_after_trials = {after}")
    text = text.replace("# drift_peak_success = 0.6", f"drift_peak_success = {peak}")
    text = text.replace("# drift_over_trials = 1000", f"drift_over_trials = {over}")
    path = tmp_path / "worn.toml"
    path.write_text(text)
    return path


# --- the planner step ---------------------------------------------------------------------


@given(st.integers(1, 400), st.integers(1, 60))
def test_sentinels_come_every_n_grid_trials(n_grid, every):
    grid = [t for t in plan_order(GridSpec(AxisRange(30, 90, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 1), 1), "random", 3)][:n_grid]
    plan = insert_sentinels(grid, SentinelSpec(*SENTINEL, every=every))
    assert [t.trial_index for t in plan] == list(range(len(plan)))
    flags = [t.sentinel for t in plan]
    assert sum(flags) == math.ceil(n_grid / every) + 1
    assert flags[0] and flags[-1]
    # The grid trials keep their order and configurations; between two sentinels at most `every`.
    assert [(t.config_index, t.x_mm, t.z_mm, t.theta_deg) for t in plan if not t.sentinel] == [
        (t.config_index, t.x_mm, t.z_mm, t.theta_deg) for t in grid
    ]
    positions = [i for i, f in enumerate(flags) if f]
    assert all(0 < b - a - 1 <= every for a, b in zip(positions, positions[1:]))
    assert all((t.x_mm, t.z_mm, t.theta_deg, t.config_index) == (*SENTINEL, -1) for t in plan if t.sentinel)


# --- the chart ----------------------------------------------------------------------------


def simulate_run_lengths(chart, p, n_chains, rng, cap):
    """Run lengths of the lattice CUSUM by brute force, vectorised over chains."""
    s = np.zeros(n_chains, dtype=np.int64)
    length = np.full(n_chains, cap, dtype=np.int64)
    alive = np.ones(n_chains, bool)
    for step in range(1, cap + 1):
        y = rng.random(n_chains) < p
        s = np.where(alive, np.maximum(0, s + np.where(y, chart.success_step, chart.failure_step)), s)
        hit = alive & (s >= chart.h_steps)
        length[hit] = step
        alive &= ~hit
        if not alive.any():
            break
    return length


@pytest.mark.slow
@pytest.mark.parametrize("p0, drop, arl", [(0.9, 0.2, 200.0), (0.97, 0.15, 300.0), (0.7, 0.25, 150.0)])
def test_the_designed_threshold_gives_the_asked_in_control_run_length(p0, drop, arl):
    chart = design_chart(p0, drop, arl)
    assert chart.p1 == pytest.approx(p0 - drop)
    # The lattice scores are the log-likelihood ratios, the failure score rounded to the lattice.
    delta, s_step, f_step = chart_scores(p0, p0 - drop)
    assert s_step * delta == pytest.approx(math.log((p0 - drop) / p0), rel=1e-12)
    assert abs(f_step * delta - math.log((1 - p0 + drop) / (1 - p0))) <= delta / 2
    # h is the smallest lattice threshold reaching the ARL asked for.
    assert chart.arl() >= arl
    assert design_chart(p0, drop, arl).h_steps == chart.h_steps
    from flexflip_cli.sentinel import average_run_length

    assert average_run_length(chart.success_step, chart.failure_step, chart.h_steps - 1, p0) < arl
    # Brute force agrees with the Markov chain, in control and out of control.
    rng = np.random.default_rng(11)
    for p, expected in ((p0, chart.arl()), (p0 - drop, chart.arl(p0 - drop))):
        lengths = simulate_run_lengths(chart, p, 4000, rng, cap=int(50 * expected))
        assert lengths.mean() == pytest.approx(expected, rel=0.08)


@pytest.mark.slow
def test_the_monitor_false_alarm_rate_on_clean_streams_is_the_designed_one():
    p0, n_streams, n_sent = 0.96, 600, 200
    spec = SentinelSpec(*SENTINEL, baseline=p0, drop=0.15, arl=600.0)
    chart = design_chart(p0, 0.15, 600.0)
    predicted = chart.alarm_probability(n_sent)
    assert 0.1 < predicted < 0.5            # the test has power both ways
    rng = np.random.default_rng(2024)
    alarms = 0
    for _ in range(n_streams):
        m = SentinelMonitor(spec)
        alarms += any(m.observe(bool(y)) is not None for y in rng.random(n_sent) < p0)
    assert stats.binomtest(alarms, n_streams, predicted).pvalue > 1e-4, (alarms, predicted * n_streams)


def test_the_monitor_alarms_soon_after_a_drop():
    spec = SentinelSpec(*SENTINEL, baseline=0.96, drop=0.15, arl=5000.0)
    rng = np.random.default_rng(5)
    delays = []
    for _ in range(200):
        m = SentinelMonitor(spec)
        ys = np.concatenate([rng.random(60) < 0.96, rng.random(400) < 0.6])
        delays.append(next((i - 60 for i, y in enumerate(ys) if m.observe(bool(y)) is not None), None))
    early = sum(d is not None and d < 0 for d in delays)
    detected = [d for d in delays if d is not None and d >= 0]
    assert early <= 10                       # P(a false alarm in 60 trials) ≈ 1 %: about 2 of 200
    assert len(detected) + early == 200      # every drifted stream alarms within 400 trials
    assert np.median(detected) <= design_chart(0.96, 0.15, 5000.0).arl(0.6) * 1.5


@settings(max_examples=60)
@given(st.lists(st.booleans(), min_size=0, max_size=300), st.sampled_from([None, 0.9]), st.integers(1, 30))
def test_replaying_the_journal_rebuilds_the_monitor(outcomes, baseline, warmup):
    spec = SentinelSpec(*SENTINEL, baseline=baseline, drop=0.3, arl=40.0, warmup=warmup)
    live = SentinelMonitor(spec)
    for i, y in enumerate(outcomes):
        if live.observe(y, i) is not None:
            live.acknowledge()   # the operator continued, or the run was stopped and resumed
    assert SentinelMonitor.replay(spec, list(enumerate(outcomes))) == live


def test_the_baseline_is_estimated_from_the_first_sentinels():
    spec = SentinelSpec(*SENTINEL, drop=0.2, arl=100.0, warmup=10)
    m = SentinelMonitor(spec)
    for y in [True] * 8 + [False] * 2:
        assert m.observe(y) is None and (m.chart is None) == (m.n < 10)
    assert m.chart.p0 == pytest.approx((8 + 0.5) / 11)
    assert m.summary()["baseline_estimated"] is True


def test_bad_sentinel_options_are_refused():
    with pytest.raises(Exception, match="X,Z,THETA"):
        SentinelSpec.parse("60,127")
    for kwargs, what in (({"every": 0}, "every"), ({"baseline": 1.0}, "baseline"), ({"drop": 0.0}, "drop"),
                         ({"baseline": 0.1, "drop": 0.2}, "below the baseline"), ({"arl": 1.0}, "arl"),
                         ({"arl": float("nan")}, "arl"), ({"warmup": 0}, "warmup")):  # fmt: skip
        with pytest.raises(Exception, match=what):
            SentinelSpec(*SENTINEL, **kwargs)
    with pytest.raises(Exception, match="finite"):
        SentinelSpec(float("inf"), 127.0, 6.2)


# --- the mock's wear knobs ----------------------------------------------------------------


def test_the_wear_knobs_lower_the_peak_linearly():
    m = SurrogateOutcome(peak_success=0.9, drift_after_trials=100, drift_peak_success=0.5, drift_over_trials=200)
    assert [m.peak_at(i) for i in (0, 100, 200, 300, 1000)] == pytest.approx([0.9, 0.9, 0.7, 0.5, 0.5])
    same_again = SurrogateOutcome(peak_success=0.9, drift_after_trials=100, drift_peak_success=0.5)
    assert same_again.peak_at(150) == pytest.approx(0.7)        # over another 100 trials by default
    step = SurrogateOutcome(peak_success=0.9, drift_after_trials=100, drift_peak_success=0.5, drift_over_trials=0)
    assert (step.peak_at(100), step.peak_at(101)) == (0.9, 0.5)
    assert SurrogateOutcome().at_trial(10**6) == SurrogateOutcome()  # no wear unless asked
    worn = m.at_trial(300)
    assert worn.success_probability(60, 127, 6.2) == pytest.approx(0.5 / 0.9 * m.success_probability(60, 127, 6.2))


def test_the_wear_knobs_are_validated():
    raw = {**_mock_raw(), "surrogate": {"drift_after_trials": 1.5}}
    with pytest.raises(Exception, match="surrogate.drift_after_trials: must be an integer"):
        parse_profile(raw)
    raw = {**_mock_raw(), "surrogate": {"drift_peak_success": 1.2}}
    with pytest.raises(Exception, match="surrogate.drift_peak_success: must be between 0 and 1"):
        parse_profile(raw)


def _mock_raw():
    import tomllib

    return tomllib.loads(MOCK_PROFILE.read_text())


# --- end to end ---------------------------------------------------------------------------


@pytest.mark.slow
def alarm_trial(stderr: str) -> int:
    """The trial index of the sentinel alarm a stopped sweep reported."""
    return int(stderr.split("sentinel alarm at trial ")[1].split(":")[0])


def alarms_over_resumes(run, limit: int = 40) -> list[int]:
    """`sweep --resume` until the run finishes (exit 0); the trial of each alarm (exit 3) on the way."""
    alarms = []
    for _ in range(limit):
        r = flexflip("sweep", "--resume", run, "--no-progress")
        if r.returncode == 0:
            return alarms
        assert r.returncode == 3, r.stderr
        alarms.append(alarm_trial(r.stderr))
    raise AssertionError(f"the run did not finish in {limit} resumes")


@pytest.mark.slow
def test_a_worn_mock_rig_raises_the_alarm_and_the_run_resumes(tmp_path):
    profile = drift_profile(tmp_path, after=100, peak=0.3, over=50)
    run = tmp_path / "run"
    args = ["sweep", "--profile", profile, "--out", run, "--no-progress", *GRID,
            "--sentinel", "60,127,6.2", "--sentinel-every", "5", "--sentinel-baseline", "0.96"]  # fmt: skip
    r = flexflip(*args)
    assert r.returncode == 3, r.stderr
    alarm_lines = [ln for ln in r.stderr.splitlines() if "sentinel alarm" in ln]
    assert len(alarm_lines) == 1 and alarm_lines[0].startswith("flexflip: sentinel alarm at trial ")
    assert "x 60 mm, z 127 mm, θ 6.2°" in alarm_lines[0] and "resume" in alarm_lines[0]
    first = alarm_trial(alarm_lines[0])
    assert first > 100                                     # not before the wear starts
    st = json.loads(flexflip("status", run, "--json").stdout)
    assert st["state"] == "stopped" and "sentinel alarm" in st["reason"] and st["sentinel"]["alarms"] == 1
    assert "sentinel  x 60 z 127 θ 6.2:" in flexflip("status", run).stdout
    # Resumed again and again, it alarms where an uninterrupted run that always continues does.
    alarms_resumed = [first] + alarms_over_resumes(run)
    assert len(alarms_resumed) >= 2
    uninterrupted = tmp_path / "uninterrupted"
    prof = load_profile(profile)
    spec = GridSpec(AxisRange(50, 70, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 3), 1)
    store = sweeps.create_run(uninterrupted, prof, spec, "random", 0,
                              sentinel=SentinelSpec(*SENTINEL, every=5, baseline=0.96))  # fmt: skip
    result = sweeps.run_stored(store, prof, on_pause=lambda why: True)
    assert result.status == "finished"
    assert [e["trial_index"] for e in read_events(uninterrupted) if e["event"] == "alarm"] == alarms_resumed
    # The sentinel rows are journaled with their flag and left out of fits.
    df = load_trials(run)
    n_sent = int(df["sentinel"].sum())
    assert n_sent == math.ceil(300 / 5) + 1 and len(df) == 300 + n_sent
    assert len(counted_trials(df)) == int(((df["sentinel"] == 0) & df["outcome"].isin(["success", "failure"])).sum())
    assert len(counted_trials(df, include_sentinel=True)) == int(df["outcome"].isin(["success", "failure"]).sum())


@pytest.mark.slow
def test_clean_mock_sweeps_raise_no_alarm(tmp_path):
    prof = load_profile()
    spec = GridSpec(AxisRange(50, 70, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 3), 1)
    watch = SentinelSpec(*SENTINEL, every=5, baseline=0.96, arl=5000.0)
    n_sent = math.ceil(300 / 5) + 1
    predicted = design_chart(0.96, watch.drop, watch.arl).alarm_probability(n_sent)
    alarms = 0
    n_sweeps = 12
    for seed in range(n_sweeps):
        store = sweeps.create_run(tmp_path / f"r{seed}", prof, spec, "random", seed, sentinel=watch)
        alarms += sweeps.run_stored(store, prof).status == "alarm"
    # At the designed rate (≈ 1 % a sweep here) 2 or more alarms in 12 sweeps has p < 0.01.
    assert predicted < 0.02 and alarms <= 1


@pytest.mark.slow
def test_bad_sentinel_input_writes_nothing(tmp_path):
    out = tmp_path / "run"
    cases = [
        ["--sentinel", "60,127"],
        ["--sentinel", "60,127,x"],
        ["--sentinel", "60,127,6.2", "--sentinel-every", "0"],
        ["--sentinel", "60,127,6.2", "--sentinel-baseline", "1.5"],
        ["--sentinel", "60,127,6.2", "--sentinel-arl", "inf"],
        ["--sentinel-every", "10"],
        ["--sentinel", "60,900,6.2"],            # outside the workspace: refused with the plan
    ]
    for extra in cases:
        r = flexflip("sweep", "--out", out, *GRID, *extra)
        assert r.returncode == 2, (extra, r.stderr)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error: ") and "Traceback" not in r.stderr
        assert tree(tmp_path) == []
    r = flexflip("sweep", "--out", out, "--no-progress", *GRID)
    assert r.returncode == 0
    r = flexflip("sweep", "--resume", out, "--sentinel", "60,127,6.2")
    assert r.returncode == 2 and "--sentinel" in r.stderr


def test_an_old_journal_without_the_sentinel_column_still_resumes(tmp_path):
    prof = load_profile()
    spec = GridSpec(AxisRange(50, 70, 10), AxisRange(120, 124, 4), AxisRange(0, 12, 6), 2)
    store = sweeps.create_run(tmp_path / "old", prof, spec, "random", 0)
    store.close()
    conn = sqlite3.connect(tmp_path / "old" / "trials.sqlite")
    conn.execute("ALTER TABLE trials DROP COLUMN sentinel")
    conn.execute("ALTER TABLE plan DROP COLUMN sentinel")
    conn.commit()
    conn.close()
    r = flexflip("sweep", "--resume", tmp_path / "old", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert len(load_trials(tmp_path / "old")) == spec.n_trials


def test_the_readme_figures_of_the_paper_grid_chart():
    """README, "The sentinel": the chart `flexflip plan` prints for the paper's grid."""
    r = flexflip("plan", "--sentinel", "60,127,6.2", "--sentinel-baseline", "0.97", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)["sentinel"]
    c = s["chart"]
    assert s["n_trials"] == 183 and s["every"] == 50 and s["arl"] == 5000
    assert (round(c["h"], 2), round(c["arl_in_control"]), round(c["arl_at_p1"], 1)) == (5.59, 5025, 29.3)
    assert round(100 * c["false_alarm_probability"], 1) == 3.3
    text = flexflip("plan", "--sentinel", "60,127,6.2", "--sentinel-baseline", "0.97").stdout
    assert "h 5.59, in-control ARL 5025 sentinel trials, ARL at 0.82 29.3; P(false alarm in this plan) 3.3 %" in text


@pytest.mark.slow
def test_fits_and_rates_leave_the_sentinel_out(tmp_path):
    run = tmp_path / "run"
    r = flexflip("sweep", "--out", run, "--no-progress", "--x", "50:70:10", "--z", "120:132:4", "--theta", "0:12:6",
                 "--repeats", "2", "--sentinel", "60,127,6.2", "--sentinel-every", "5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    df = load_trials(run)
    assert int(df["sentinel"].sum()) == math.ceil(72 / 5) + 1
    configs = json.loads(flexflip("rates", run, "--json").stdout)["configurations"]
    assert len(configs) == 36 and all(c["n"] == 2 for c in configs)
    assert not any(c["theta_deg"] == 6.2 for c in configs)
    # The same rows without the sentinel, as a CSV, fit to the same law.
    plain = tmp_path / "plain.csv"
    df[df["sentinel"] == 0].to_csv(plain, index=False)
    fits = [json.loads(flexflip("fit", src, "--json", "--n-boot", "50").stdout) for src in (run, plain)]
    assert fits[0]["law"] == fits[1]["law"] and fits[0]["n_trials"] == fits[1]["n_trials"] == 72


# --- the sentinel in an adaptive sweep ---------------------------------------------------


ADAPTIVE = ["--adaptive", "--batch", "20", "--max-trials", "200"]


def design_and_sentinels(run) -> tuple[list, list[dict]]:
    from flexflip_cli.store import read_batches

    conn = sqlite3.connect(run / "trials.sqlite")
    plan = conn.execute("SELECT trial_index, batch, sentinel, x_mm, z_mm, theta_deg FROM plan ORDER BY trial_index").fetchall()
    conn.close()
    return plan, read_batches(run)


def test_an_adaptive_run_places_its_sentinels_as_a_grid_sweep_does_and_its_design_never_sees_them(tmp_path):
    from flexflip_cli.adaptive.planner import AdaptiveSettings

    prof = load_profile()
    spec = GridSpec(AxisRange(50, 70, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 3), 1)
    every = 25
    store = sweeps.create_adaptive_run(tmp_path / "run", prof, spec, AdaptiveSettings(max_trials=200, batch=20), 2,
                                       sentinel=SentinelSpec(*SENTINEL, every=every))
    assert sweeps.run_stored(store, prof, planner=sweeps.planner_for(store)).status == "finished"
    plan, decisions = design_and_sentinels(tmp_path / "run")
    flags = [bool(s) for _, _, s, *_ in plan]
    n_design = flags.count(False)
    assert decisions[-1]["stop"] and n_design <= 200  # --max-trials counts the design's trials only
    assert sum(flags) == math.ceil(n_design / every) + 1 and flags[0] and flags[-1]
    design_before = [flags[:i].count(False) for i, f in enumerate(flags) if f]
    assert all(n % every == 0 for n in design_before[:-1]) and design_before[-1] == n_design
    assert all((x, z, t) == SENTINEL for _, _, s, x, z, t in plan if s)
    assert [b for _, b, *_ in plan] == sorted(b for _, b, *_ in plan)  # each sentinel inside its batch
    # Each decision's posterior was fitted to the design's trials before it, no sentinel among them.
    for d in decisions[1:]:
        before = [f for (_, b, *_), f in zip(plan, flags) if b < d["batch"]]
        assert d["law"]["n_trials"] == before.count(False)


@pytest.mark.slow
def test_a_worn_rig_alarms_an_adaptive_run_and_each_resume_goes_on_as_the_uninterrupted_run(tmp_path):
    from flexflip_cli.adaptive.planner import AdaptiveSettings

    profile = drift_profile(tmp_path, after=60, peak=0.3, over=30)
    run = tmp_path / "run"
    watch = ["--sentinel", "60,127,6.2", "--sentinel-every", "5", "--sentinel-baseline", "0.96"]
    r = flexflip("sweep", "--profile", profile, "--out", run, "--no-progress", *GRID, *ADAPTIVE, "--seed", "2", *watch)
    assert r.returncode == 3, r.stderr
    alarms = [alarm_trial(r.stderr)] + alarms_over_resumes(run)
    assert len(alarms) >= 2 and alarms[0] > 60

    prof = load_profile(profile)
    spec = GridSpec(AxisRange(50, 70, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 3), 1)
    store = sweeps.create_adaptive_run(tmp_path / "once", prof, spec, AdaptiveSettings(max_trials=200, batch=20), 2,
                                       sentinel=SentinelSpec(*SENTINEL, every=5, baseline=0.96))
    result = sweeps.run_stored(store, prof, planner=sweeps.planner_for(store), on_pause=lambda why: True)
    assert result.status == "finished"
    assert [e["trial_index"] for e in read_events(tmp_path / "once") if e["event"] == "alarm"] == alarms
    resumed, uninterrupted = design_and_sentinels(run), design_and_sentinels(tmp_path / "once")
    assert resumed[0] == uninterrupted[0]
    assert [d["configs"] for d in resumed[1]] == [d["configs"] for d in uninterrupted[1]]


def test_a_sentinel_outside_the_limits_refuses_an_adaptive_run(tmp_path):
    r = flexflip("sweep", "--out", tmp_path / "run", *GRID, *ADAPTIVE, "--sentinel", "60,900,6.2")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "limit violation" in r.stderr
    assert tree(tmp_path) == []
