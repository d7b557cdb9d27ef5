"""An adaptive sweep on the real rig's backends: the UR driver over the recording fake of ur_rtde,
the serial regulators over the reference bridge on a real pty; only the judge is the mock (the
outcome comes from the profile's model). The design chooses the configurations, the real drivers
carry them out: every pose sent to the controller and every pressure sent to the bridge must be
inside the profile's limits, and the rig must end stopped and vented, as on a grid sweep."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from flexflip_cli import sweeps
from flexflip_cli.adaptive.planner import AdaptiveSettings
from flexflip_cli.backends import real as real_backends
from flexflip_cli.backends.ur import UrArm
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.profile import load_profile
from flexflip_cli.store import read_batches, read_trials
from helpers import PAPER_PROFILE
from tests.fakes.fake_rtde import FakeUr
from tests.fakes.serial_fakes import PtyBridge, pty_bridge

GRID = GridSpec(AxisRange(50, 70, 10), AxisRange(120, 132, 4), AxisRange(0, 20, 2), 1)
TIMING = ("localize_s", "move_overhead_s", "fix_s", "flex_s", "judge_s", "reset_s")


def real_profile(tmp_path: Path, port: str) -> Path:
    """paper_ur10.toml on a UR and a serial bridge at `port`; camera, localizer and judge mocked;
    phase waits of 1 ms (the real clock waits them out)."""
    text = PAPER_PROFILE.read_text()
    for real, mock in (('camera = "opencv"', 'camera = "mock"'), ('localizer = "apriltag"', 'localizer = "mock"'),
                       ('judge = "vision"', 'judge = "mock"'), ('port = "/dev/ttyUSB0"', f'port = "{port}"')):
        assert real in text, real
        text = text.replace(real, mock, 1)
    lines = [f"{line.split('=')[0].strip()} = 0.001" if line.split("=")[0].strip() in TIMING else line
             for line in text.splitlines()]
    path = tmp_path / "rig.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_an_adaptive_sweep_on_the_ur_and_serial_drivers_keeps_every_limit_and_ends_safe(tmp_path, monkeypatch):
    ur = FakeUr(tcp_pose=[0.660, 0.0, 0.350, math.pi, 0.0, 0.0])
    monkeypatch.setattr(real_backends, "build_arm", lambda prof: UrArm(
        real_backends.arm_config(prof), real_backends.safety_config(prof),
        control_factory=ur.control, receive_factory=ur.receive))
    bridge = PtyBridge()
    with pty_bridge(bridge) as port:
        prof = load_profile(real_profile(tmp_path, port))
        assert prof.devices["arm"] == "ur_rtde" and prof.devices["regulators"] == "serial" and not prof.is_mock
        settings = AdaptiveSettings(max_trials=60, batch=10)
        store = sweeps.create_adaptive_run(tmp_path / "run", prof, GRID, settings, seed=4)
        result = sweeps.run_stored(store, prof, planner=sweeps.planner_for(store))
    assert result.status == "finished", result.message

    trials, decisions = read_trials(tmp_path / "run"), read_batches(tmp_path / "run")
    assert decisions[-1]["stop"] and 20 < len(trials) <= 60
    assert set(trials["outcome"]) <= {"success", "failure"} and trials["batch"].notna().all()
    candidates = {(x, z, t) for x in GRID.x.values() for z in GRID.z.values() for t in GRID.theta.values()}
    assert {tuple(c) for d in decisions for c in d["configs"]} <= candidates
    assert set(zip(trials["x_mm"], trials["z_mm"], trials["theta_deg"])) <= candidates

    # Every pose the controller was sent: inside the workspace, above the TCP floor (metres there).
    safety = prof.section("safety")
    lo, hi = safety["workspace_min_mm"], safety["workspace_max_mm"]
    moves = [args[0] for name, args in ur.calls if name == "moveL"]
    assert len(moves) >= 3 * len(trials)
    for pose in moves:
        p_mm = [1000.0 * v for v in pose[:3]]
        assert all(a - 1e-6 <= v <= b + 1e-6 for v, a, b in zip(p_mm, lo, hi)), p_mm
        assert p_mm[2] >= safety["min_tcp_height_mm"] - 1e-6, p_mm
    # Every pressure the bridge was sent: within [0, max_mpa]; both fingers driven in every trial.
    sets = [line.split() for line in bridge.received if line.startswith("SET ")]
    kpa = [float(v) for _, _, v in sets]
    assert kpa and min(kpa) >= 0.0 and max(kpa) <= 1000.0 * prof.section("regulators")["max_mpa"] + 1e-9
    assert {ch for _, ch, v in sets if float(v) > 0} == {"1", "2"}
    # The end: the arm told to stop and the regulators vented after the last command of each.
    last_set = max(i for i, line in enumerate(bridge.received) if line.startswith("SET "))
    assert "VENT" in bridge.received[last_set:] and bridge.kpa == {1: 0.0, 2: 0.0}
    names = [name for name, _ in ur.calls]
    last_move = max(i for i, name in enumerate(names) if name == "moveL")
    assert "stopL" in names[last_move:]


@pytest.mark.parametrize("limit", ["min_tcp_height_mm = 105.0", "workspace_max_mm = [900.0, 300.0, 600.0]"])
def test_a_candidate_outside_the_real_profiles_limits_refuses_the_adaptive_run(tmp_path, limit):
    """Later batches may choose any candidate, so all are checked before the run exists."""
    text = real_profile(tmp_path, "/dev/null").read_text()
    stricter = {"min_tcp_height_mm = 105.0": "min_tcp_height_mm = 160.0",
                "workspace_max_mm = [900.0, 300.0, 600.0]": "workspace_max_mm = [900.0, 300.0, 180.0]"}[limit]
    assert limit in text
    path = tmp_path / "strict.toml"
    path.write_text(text.replace(limit, stricter))
    from flexflip_cli.errors import SafetyError

    with pytest.raises(SafetyError, match="limit violation"):
        sweeps.create_adaptive_run(tmp_path / "run", load_profile(path), GRID, AdaptiveSettings(max_trials=60, batch=10), 4)
    assert not (tmp_path / "run").exists()
