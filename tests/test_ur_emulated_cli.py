"""The CLI, as a user runs it, against the emulated UR controller through the installed ur_rtde:
`flexflip check` on the paper's profile pointed at the emulator (the arm and the regulators on
the UR's analog outputs real, the camera, localizer and judge on their mocks)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from flexflip_cli.geometry import Pose
from tests.fakes.ur_emulator import UrEmulator
from tests.helpers import PAPER_PROFILE, flexflip

pytestmark = pytest.mark.slow

# The flange where the profile's TCP (180 mm) is at its observe pose (660, 0, 350) mm, palm down.
FLANGE = [0.660, 0.0, 0.530, math.pi, 0.0, 0.0]


def emulator_profile(path: Path, host: str) -> Path:
    """paper_ur10.toml with the arm and the analog-output regulators at `host`, the rest mocks."""
    text = PAPER_PROFILE.read_text()
    for old, new in [('host = "192.168.1.10"', f'host = "{host}"'),
                     ('regulators = "serial"', 'regulators = "ur_analog"'),
                     ('camera = "opencv"', 'camera = "mock"'), ('localizer = "apriltag"', 'localizer = "mock"'),
                     ('judge = "vision"', 'judge = "mock"'),
                     ('# [regulators.ur_analog]\n# outputs = [0, 1]', '[regulators.ur_analog]\noutputs = [0, 1]'),
                     ('# signal = "0-10V"', 'signal = "0-10V"')]:
        assert old in text, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


@pytest.fixture
def emu() -> Iterator[UrEmulator]:
    with UrEmulator(flange_pose=FLANGE) as e:
        yield e


def test_check_connects_each_device_and_moves_nothing(emu: UrEmulator, tmp_path: Path) -> None:
    result = flexflip("check", "--profile", emulator_profile(tmp_path / "rig.toml", emu.host))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert f"arm: ok: connected to {emu.host}:30004" in lines
    assert {"arm: ok: robot mode RUNNING", "arm: ok: safety mode NORMAL",
            "arm: ok: TCP inside the profile's limits"} <= set(lines)
    assert f"regulators: ok: UR analog outputs (0, 1) on {emu.host}, signal 0-10V" in lines
    assert "camera: ok: mock backend: nothing to connect" in lines
    log = emu.log()
    assert not [e for e in log if e["kind"] in ("moveL", "program")]  # no script taken over
    # the regulators were vented on open and on close, in volts
    assert [(e["output"], e["value"], e["domain"]) for e in log if e["kind"] == "analog_out"] == \
        [(0, 0.0, "voltage"), (1, 0.0, "voltage")] * 2


def test_check_move_goes_to_the_observe_pose_and_back_in_the_controllers_units(emu: UrEmulator,
                                                                              tmp_path: Path) -> None:
    result = flexflip("check", "--profile", emulator_profile(tmp_path / "rig.toml", emu.host), "--move")
    assert result.returncode == 0, result.stderr
    assert "arm: ok: moved to the observe pose and back" in result.stdout.splitlines()
    log = [e for e in emu.log() if e["kind"] not in ("dashboard", "rtde_output_setup", "program")]
    names = [e["kind"] for e in log]
    assert names.index("setTcp") < names.index("moveL")
    assert [e["tcp"] for e in log if e["kind"] == "setTcp"] == [[0.0, 0.0, 0.18, 0.0, 0.0, 0.0]]
    moves = [e for e in log if e["kind"] == "moveL"]
    observe = Pose((660.0, 0.0, 350.0), (math.pi, 0.0, 0.0))
    assert len(moves) == 2
    assert Pose.from_ur(moves[0]["pose"]).distance_mm(observe) < 0.01
    assert Pose.from_ur(moves[0]["pose"]).angle_to_deg(observe) < 0.01
    # back to where the TCP was once the profile's TCP was set: the flange had not moved
    assert Pose.from_ur(moves[1]["pose"]).distance_mm(observe) < 0.01
    for m in moves:  # approach speed 50 mm/s, acceleration 1000 mm/s²
        assert (m["speed"], m["accel"], m["problems"]) == (pytest.approx(0.05), pytest.approx(1.0), [])
    assert names[-1] != "moveL" and "stopl" in names[names.index("moveL"):]


@pytest.mark.parametrize("setup, message", [
    ({"remote_control": False}, "arm: FAILED: not in remote control: switch the pendant to Remote Control"),
    ({"robot_mode": 3}, "arm: FAILED: the arm is not running (robot mode POWER_OFF): power it on"),
    ({"fault": "protective_stop"}, "arm: FAILED: protective stop: clear it on the pendant"),
])
def test_check_says_why_the_arm_cannot_be_driven(tmp_path: Path, setup: dict, message: str) -> None:
    with UrEmulator(flange_pose=FLANGE, remote_control=setup.get("remote_control", True)) as emu:
        if "robot_mode" in setup:
            emu.request("set", robot_mode=setup["robot_mode"])
        if "fault" in setup:
            emu.inject(setup["fault"])
        result = flexflip("check", "--profile", emulator_profile(tmp_path / "rig.toml", emu.host))
    assert result.returncode == 3
    assert any(line.startswith(message) for line in result.stderr.splitlines()), result.stderr
    assert "Traceback" not in result.stderr
