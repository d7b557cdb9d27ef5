"""A sweep on the paper's profile with the arm (and the regulators on the UR's analog outputs)
real, through the installed ur_rtde, against the emulated controller; the camera, localizer and
judge on their mocks. The twin records every command: the tests check what reached the
controller against the plan, computed here from the profile's frames, not by flexflip."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flexflip_cli.geometry import Pose
from flexflip_cli.profile import load_profile
from flexflip_cli.rig import build_mock_rig
from tests.fakes.ur_emulator import UrEmulator
from tests.helpers import ROOT, Timing, interpreter_start
from tests.test_ur_emulated_cli import FLANGE, emulator_profile

pytestmark = pytest.mark.slow

# From hardware_profiles/paper_ur10.toml
ORIGIN_MM, PRE_APPROACH_MM = (600.0, 0.0, 0.0), 30.0
TRAVEL, APPROACH, ACCEL = 0.250, 0.050, 1.000  # m/s, m/s, m/s²
BOX_MIN, BOX_MAX, MIN_HEIGHT = (0.300, -0.300, 0.050), (0.900, 0.300, 0.600), 0.105


def fast_profile(tmp_path: Path, host: str) -> Path:
    """The emulator profile with the mock phases (localize, fix, flex, judge) made short."""
    path = emulator_profile(tmp_path / "rig.toml", host)
    text = path.read_text()
    for key in ("localize_s", "fix_s", "flex_s", "judge_s", "reset_s", "move_overhead_s"):
        text = "\n".join(f"{key} = 0.01" if line.startswith(f"{key} =") else line for line in text.splitlines())
    # the hand's payload (the paper gives none: an estimate)
    text = text.replace("lift_mm = 5.0\n", "lift_mm = 5.0\npayload_kg = 0.9\npayload_cog_m = [0.0, 0.0, 0.07]\n")
    path.write_text(text + "\n")
    return path


def hand_rotation(theta_deg: float) -> Pose:
    """The hand in the strip frame (yaw 0: the base's axes): palm down, turned θ about Y."""
    return Pose((0.0, 0.0, 0.0), (0.0, math.radians(theta_deg), 0.0)) @ Pose((0.0, 0.0, 0.0), (math.pi, 0.0, 0.0))


def sweep(profile: Path, out: Path, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--profile", str(profile),
                             "--out", str(out), "--no-progress", "--seed", "1", "--yes", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_a_sweeps_moves_reach_the_controller_as_planned(tmp_path: Path) -> None:
    with UrEmulator(flange_pose=FLANGE) as emu:
        profile = fast_profile(tmp_path, emu.host)
        proc = sweep(profile, tmp_path / "run",
                     "--x", "50:70:20", "--z", "125:125:1", "--theta", "-4:6:10", "--repeats", "1",
                     "--order", "serpentine")
        out, err = proc.communicate(timeout=600)
        log = emu.log()
    assert proc.returncode == 0, err
    with sqlite3.connect(tmp_path / "run" / "trials.sqlite") as db:
        trials = db.execute("SELECT x_mm, z_mm, theta_deg, outcome, tcp_x_mm, tcp_y_mm, tcp_z_mm "
                            "FROM trials ORDER BY started_at").fetchall()
    assert len(trials) == 4 and all(t[3] in ("success", "failure") for t in trials)
    names = [e["kind"] for e in log]
    moves = [e for e in log if e["kind"] == "moveL"]
    # The profile's TCP and payload before the first move; every command in metres and radians.
    assert names.index("setTcp") < names.index("moveL") and names.index("setPayload") < names.index("moveL")
    assert [(e["mass"], e["cog"]) for e in log if e["kind"] == "setPayload"] == [(0.9, [0.0, 0.0, 0.07])]
    assert {tuple(e["tcp"]) for e in moves} == {(0.0, 0.0, 0.18, 0.0, 0.0, 0.0)}
    assert all(e["problems"] == [] for e in moves)
    # Nothing left the profile's workspace or came nearer the table than the minimum height,
    # and the controller's safety system never had to act.
    for e in moves:
        x, y, z = e["pose"][:3]
        assert all(lo <= c <= hi for c, lo, hi in zip((x, y, z), BOX_MIN, BOX_MAX)) and z >= MIN_HEIGHT
    assert "protective_stop" not in names and "safety_limit" not in names
    # Where the mock localizer found the strip, trial by trial: the profile's nominal strip
    # jittered by its seeded noise (a partly mocked rig seeds its mocks with 0), once a trial.
    localizer = build_mock_rig(load_profile(profile), 0).localizer
    strips = [localizer.locate(None, None).base_strip for _ in trials]
    # Each trial: down to the target at the approach speed from a pre-approach pose straight
    # above it; the target is the planned (x, z, θ) through the strip frame.
    targets = [i for i, e in enumerate(moves) if e["speed"] == pytest.approx(APPROACH)
               and i > 0 and moves[i - 1]["pose"][2] > e["pose"][2]]
    assert len(targets) == len(trials)
    for i, strip, (x_mm, z_mm, theta, _outcome, tx, ty, tz) in zip(targets, strips, trials):
        target, pre = Pose.from_ur(moves[i]["pose"]), Pose.from_ur(moves[i - 1]["pose"])
        assert strip.angle_to_deg(Pose()) < 1e-9 and abs(strip.t_mm[2]) < 1e-9  # on the table, yaw 0
        assert math.dist(strip.t_mm, ORIGIN_MM) < 1.5
        planned = Pose((strip.t_mm[0] + x_mm, strip.t_mm[1], strip.t_mm[2] + z_mm), hand_rotation(theta).rotvec)
        assert target.distance_mm(planned) < 0.01 and target.angle_to_deg(planned) < 0.01
        assert pre.angle_to_deg(target) < 0.01
        assert math.dist(pre.t_mm, (*target.t_mm[:2], target.t_mm[2] + PRE_APPROACH_MM)) < 0.01
        # The journal's TCP is the one the controller reported, at the target.
        assert math.dist((tx, ty, tz), target.t_mm) < 0.01
    # Travel at the profile's speed, the approach at its approach speed, one acceleration.
    assert {round(e["speed"], 9) for e in moves} == {TRAVEL, APPROACH}
    assert {round(e["accel"], 9) for e in moves} == {ACCEL}


def test_sigterm_mid_move_stops_the_arm_then_sends_nothing_but_stops(tmp_path: Path) -> None:
    baseline = interpreter_start()
    before = baseline()
    with UrEmulator(flange_pose=FLANGE) as emu:
        proc = sweep(fast_profile(tmp_path, emu.host), tmp_path / "run",
                     "--x", "50:50:1", "--z", "125:125:1", "--theta", "0:0:1", "--repeats", "3")
        try:
            # the second move of the first trial: from the observe pose down to the pre-approach
            emu.wait_for(lambda st: st["moves_started"] >= 2 and st["moving"], timeout_s=120.0,
                         what="a move in progress")
            sent_at = time.monotonic() - emu.t0
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        log = emu.log()
    assert proc.returncode == 130, err
    after = [e for e in log if e["t"] >= sent_at and e["kind"] not in ("dashboard", "rtde_output_setup",
                                                                         "at_rest")]
    stops = [e for e in after if e["kind"] == "stopl"]
    assert stops and stops[0]["moving"], after  # the arm was stopped mid-move
    latency = stops[0]["t"] - sent_at
    print(f"stop {latency * 1000:.1f} ms after SIGTERM")
    assert Timing(latency, max(before, baseline())).within(0.1), latency
    # After the signal: stops, the regulators vented (0 V on both outputs), nothing else.
    assert {e["kind"] for e in after} <= {"stopl", "analog_out", "isSteady"}
    assert all(e["value"] == 0.0 for e in after if e["kind"] == "analog_out")
    assert "moveL" not in {e["kind"] for e in after}
    assert "resume" in err.lower() or "--resume" in (out + err)


def recover(emu: UrEmulator, fault: str) -> None:
    """What the operator does at the pendant, here through the dashboard server (UR's documented
    recovery): unlock a protective stop; after an emergency stop, release the button, power on and
    release the brakes."""
    from flexflip_cli.backends.ur import dashboard_query

    if fault == "protective_stop":
        assert dashboard_query(emu.host, ["unlock protective stop"], 10.0) == ["Protective stop releasing"]
    else:
        emu.request("set", safety_mode=1)  # the emergency-stop button released
        assert dashboard_query(emu.host, ["power on", "brake release"], 10.0) == ["Powering on", "Brake releasing"]


@pytest.mark.parametrize("fault", ["protective_stop", "emergency_stop"])
def test_a_safety_stop_mid_sweep_is_a_fault_the_rig_is_made_safe_and_the_sweep_resumes(
        tmp_path: Path, fault: str) -> None:
    run = tmp_path / "run"
    with UrEmulator(flange_pose=FLANGE) as emu:
        profile = fast_profile(tmp_path, emu.host)
        emu.arm(fault, on_move=3, at_fraction=0.5)  # the first trial's descent to its target
        proc = sweep(profile, run, "--x", "50:50:1", "--z", "125:125:1", "--theta", "0:6:6", "--repeats", "1")
        out, err = proc.communicate(timeout=300)
        stopped_log = emu.log()
        recover(emu, fault)
        resumed = subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--resume", str(run),
                                  "--no-progress", "--yes"], capture_output=True, text=True, timeout=300,
                                 env={**os.environ, "PYTHONPATH": str(ROOT)})
    words = fault.replace("_", " ")
    assert proc.returncode == 3
    assert err.strip().splitlines()[-1].startswith(f"flexflip: error: UR arm: {words} during move to (650.")
    assert "Traceback" not in err
    with sqlite3.connect(run / "trials.sqlite") as db:
        attempts = db.execute("SELECT trial_index, attempt, outcome, reason FROM attempts ORDER BY id").fetchall()
        trials = db.execute("SELECT trial_index, outcome, attempt FROM trials ORDER BY trial_index").fetchall()
    assert attempts[0][2] == "fault" and f"{words} during move" in attempts[0][3]
    # After the stop nothing moved, and both regulators were vented (0 V).
    at = next(e["t"] for e in stopped_log if e["kind"] == fault)
    after = [e for e in stopped_log if e["t"] > at and e["kind"] not in ("dashboard", "rtde_output_setup")]
    assert "moveL" not in [e["kind"] for e in after]
    vents = [e for e in after if e["kind"] == "analog_out"]
    assert vents and all(e["value"] == 0.0 for e in vents)
    # Resumed once the operator recovered: the faulted trial is done again, the sweep finishes.
    assert resumed.returncode == 0, resumed.stderr
    assert [t[1] in ("success", "failure") for t in trials] == [True, True]
    assert trials[attempts[0][0]][2] == 2


def test_a_connection_lost_mid_sweep_is_a_fault_exit_3_and_says_the_rig_may_not_be_safe(tmp_path: Path) -> None:
    # The controller goes away mid-move: nothing can stop the arm or vent the regulators (they
    # hang on its analog outputs), and the sweep says so and ends as a hardware error.
    run = tmp_path / "run"
    with UrEmulator(flange_pose=FLANGE) as emu:
        emu.arm("drop_and_refuse", on_move=3, at_fraction=0.3)
        proc = sweep(fast_profile(tmp_path, emu.host), run, "--x", "50:50:1", "--z", "125:125:1",
                     "--theta", "0:6:6", "--repeats", "1")
        out, err = proc.communicate(timeout=300)
    assert proc.returncode == 3, err  # not an abort inside ur_rtde
    last = err.strip().splitlines()[-1]
    assert last.startswith("flexflip: error: UR arm: the connection was lost during the move to (650.")
    assert "cannot send a stop: the connection was lost; stop the arm on the pendant" in last
    assert last.endswith("the rig may not be safe")
    assert "Traceback" not in err
    with sqlite3.connect(run / "trials.sqlite") as db:
        (outcome, reason), = db.execute("SELECT outcome, reason FROM attempts").fetchall()
    assert outcome == "fault" and reason.startswith("UR arm: the connection was lost during the move")
