"""The sentinel on the mock rig: detection delay on worn sweeps, false alarms on clean ones.

Run: pytest tests/benchmarks/bench_sentinel.py -s

60 sweeps with wear and 60 without, each 1260 grid trials (x 50–70/10, z 116–135/1,
θ 0–12/2, × 3) with the paper's configuration (60, 127, 6.2) as sentinel every 10 trials
(127 sentinel trials a sweep). Wear: the band's peak falls from 0.97 at trial 600 to 0.60 at
trial 900. The chart: the default drop 0.15 and in-control ARL 5000 sentinel trials, with the
baseline given (the mock's true rate at the sentinel) and estimated (the first 20 sentinels).
"""

from __future__ import annotations

import numpy as np
import pytest

from flexflip_cli import sweeps
from flexflip_cli.backends.surrogate import SurrogateOutcome
from flexflip_cli.events import read_events
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.profile import load_profile, parse_profile
from flexflip_cli.sentinel import SentinelSpec, design_chart

N_SWEEPS = 60
GRID = GridSpec(AxisRange(50, 70, 10), AxisRange(116, 135, 1), AxisRange(0, 12, 2), 3)
EVERY, ONSET, OVER, WORN_PEAK = 10, 600, 300, 0.60
SENTINEL = (60.0, 127.0, 6.2)


def true_sentinel_rate(model: SurrogateOutcome, n: int = 400_000) -> float:
    """The mock's success rate at the sentinel, positioning noise included (Monte Carlo)."""
    rng = np.random.default_rng(99)
    x = SENTINEL[0] + rng.normal(0, model.position_noise_mm, n)
    z = SENTINEL[1] + rng.normal(0, model.position_noise_mm, n)
    return float(np.mean(model.success_probability(x, z, SENTINEL[2])))


def worn_profile():
    prof = load_profile()
    data = {**prof.data, "surrogate": {**prof.section("surrogate"), "drift_after_trials": ONSET,
                                       "drift_peak_success": WORN_PEAK, "drift_over_trials": OVER}}  # fmt: skip
    return parse_profile(data, "bench:worn")


def first_alarm(run) -> int | None:
    alarms = [e["trial_index"] for e in read_events(run) if e["event"] == "alarm"]
    return alarms[0] if alarms else None


def sweep_once(tmp_path, name, prof, seed, watch) -> int | None:
    store = sweeps.create_run(tmp_path / name, prof, GRID, "random", seed, sentinel=watch)
    sweeps.run_stored(store, prof)  # no one to ask: the first alarm stops the sweep
    return first_alarm(tmp_path / name)


@pytest.mark.benchmark
def test_sentinel_detection_delay_and_false_alarms(tmp_path):
    clean, worn = load_profile(), worn_profile()
    p0 = true_sentinel_rate(SurrogateOutcome.from_mapping(clean.section("surrogate")))
    n_sent = -(-GRID.n_trials // EVERY) + 1
    specs = {"given": SentinelSpec(*SENTINEL, every=EVERY, baseline=round(p0, 3)),
             "estimated": SentinelSpec(*SENTINEL, every=EVERY)}  # fmt: skip
    chart = design_chart(round(p0, 3), specs["given"].drop, specs["given"].arl)
    print(f"\nsentinel rate on the clean mock {p0:.4f}; chart p0 {chart.p0} → p1 {chart.p1:.2f}, h {chart.h:.2f}, "
          f"in-control ARL {chart.arl():.0f} sentinel trials")
    print(f"{N_SWEEPS} sweeps each of {GRID.n_trials} grid + {n_sent} sentinel trials; "
          f"wear: peak 0.97 → {WORN_PEAK} over trials {ONSET}–{ONSET + OVER}")
    predicted = chart.alarm_probability(n_sent)
    for how, watch in specs.items():
        false = [sweep_once(tmp_path, f"c-{how}-{s}", clean, s, watch) for s in range(N_SWEEPS)]
        hits = [sweep_once(tmp_path, f"w-{how}-{s}", worn, s, watch) for s in range(N_SWEEPS)]
        n_false = sum(a is not None for a in false)
        early = sum(a is not None and a < ONSET for a in hits)
        delays = np.array([a - ONSET for a in hits if a is not None and a >= ONSET])
        print(f"baseline {how:9s}: clean sweeps with a false alarm {n_false}/{N_SWEEPS} "
              f"(designed {predicted * N_SWEEPS:.1f}/{N_SWEEPS} = {predicted:.1%} at the given baseline); "
              f"worn sweeps detected {len(delays)}/{N_SWEEPS}, before the onset {early}; "
              f"delay after onset median {np.median(delays):.0f} trials (≈ {np.median(delays) / (EVERY + 1):.0f} "
              f"sentinel trials), 90th percentile {np.percentile(delays, 90):.0f}, max {delays.max():.0f}")
        assert len(delays) >= N_SWEEPS * 0.9
