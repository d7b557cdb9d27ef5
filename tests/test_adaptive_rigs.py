"""`plan --adaptive --rigs N`: the wall-clock time of an adaptive shared run on N rigs, and the
share of it each rig waits at the batch boundaries (sweeps.rig_schedule)."""

from __future__ import annotations

import json

import pytest

from flexflip_cli.sweeps import rig_schedule
from tests.helpers import flexflip

SMALL = ["--x", "40:80:20", "--z", "120:132:2", "--theta", "0:12:2", "--max-trials", "60", "--batch", "10"]


def test_a_batch_runs_in_rounds_of_n_rigs_and_every_rig_waits_while_the_next_is_planned():
    # Two batches of 10 trials (2 s each) and the final decision, 1 s of planning before each.
    three = rig_schedule([10, 10, 0], [1.0, 1.0, 1.0], 2.0, 3)
    assert three["wall_s"] == 3.0 + 2.0 * (4 + 4)  # ceil(10 / 3) rounds a batch
    assert three["idle_at_batch_ends_s"] == 2.0 * (2 + 2)  # two rigs idle in each batch's last round
    assert three["idle_fraction"] == pytest.approx(1 - 40.0 / (3 * 19.0), abs=1e-4)
    one = rig_schedule([10, 10, 0], [1.0, 1.0, 1.0], 2.0, 1)
    assert (one["wall_s"], one["idle_at_batch_ends_s"]) == (43.0, 0.0)
    assert one["idle_fraction"] == pytest.approx(3.0 / 43.0, abs=1e-4)
    # Batches that fill every round leave the rigs idle only while planning.
    assert rig_schedule([6, 6], [0.0, 0.0], 2.0, 3)["idle_fraction"] == 0.0


def test_plan_rigs_gives_the_wall_time_of_the_simulated_design_on_n_rigs():
    docs = {}
    for n in (1, 2, 4):
        r = flexflip("plan", "--adaptive", *SMALL, "--rigs", n, "--json", timeout=600)
        assert r.returncode == 0, r.stderr
        docs[n] = json.loads(r.stdout)["adaptive"]
    rig_s = docs[1]["estimated_rig_time_s"]
    assert docs[1]["rigs"]["wall_s"] == pytest.approx(rig_s + docs[1]["rigs"]["planning_s"], abs=0.2)
    for n in (2, 4):
        r = docs[n]["rigs"]
        assert r["n"] == n and docs[n]["n_trials"] == docs[1]["n_trials"]  # the same design, simulated again
        assert rig_s / n <= r["wall_s"] - r["planning_s"] + 0.1 <= rig_s / n + docs[n]["n_batches"] * r["trial_s"] + 0.1
        assert 0.0 <= r["idle_fraction"] < 1.0
    text = flexflip("plan", "--adaptive", *SMALL, "--rigs", "3", timeout=600)
    assert text.returncode == 0 and "rigs       3 rigs: wall ≈ " in text.stdout and "idle" in text.stdout


@pytest.mark.parametrize("args, message", [(["--rigs", "2"], "add --adaptive"),
                                           (["--adaptive", "--rigs", "0"], "--rigs"),
                                           (["--adaptive", "--rigs", "65"], "--rigs")])
def test_bad_rigs_exit_2_with_one_line(args, message):
    r = flexflip("plan", *args)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: ") and message in lines[0], r.stderr
