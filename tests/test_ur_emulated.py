"""flexflip's real UR backend through the installed ur_rtde, over the wire, against an emulated
controller (tests/fakes/ur_emulator.py). Nothing here replaces ur_rtde: the emulator listens with
UR's own port numbers on a loopback address of its own, and its kinematic twin records what
arrived, in the controller's units, and stops the arm as a controller's safety system would.

Each test connects for real (the handshake probe, the rehearsal in a child process, then the
interfaces), which takes seconds: they are marked slow.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest

from flexflip_cli.backends.hw_config import ArmConfig, RegulatorConfig, SafetyConfig, UrAnalogSettings
from flexflip_cli.backends.ur import UrArm
from flexflip_cli.backends.ur_analog import UrAnalogRegulators
from flexflip_cli.errors import HardwareError, SafetyStop
from flexflip_cli.geometry import Pose
from tests.fakes.ur_emulator import UrEmulator

pytestmark = pytest.mark.slow

# The paper's rig: its limits, speeds and TCP offset (hardware_profiles/paper_ur10.toml).
SAFETY = SafetyConfig((300.0, -300.0, 50.0), (900.0, 300.0, 600.0), 0.0, 105.0)
TCP = (0.0, 0.0, 0.180, 0.0, 0.0, 0.0)
# The flange where the TCP, once set, is at the profile's observe pose (0.66, 0, 0.35), palm down.
FLANGE = [0.660, 0.0, 0.530, math.pi, 0.0, 0.0]
DOWN = (math.pi, 0.0, 0.0)


def config(host: str, **kw: object) -> ArmConfig:
    args: dict[str, object] = dict(host=host, connect_timeout_s=10.0, speed_mm_s=250.0,
                                   accel_mm_s2=1000.0, approach_speed_mm_s=50.0, tcp_offset=TCP)
    args.update(kw)
    return ArmConfig(**args)  # type: ignore[arg-type]


@pytest.fixture
def emu() -> Iterator[UrEmulator]:
    with UrEmulator(flange_pose=FLANGE) as e:
        yield e


def tilted(theta_deg: float) -> tuple[float, float, float]:
    """Palm down turned theta about the base's Y axis, as a rotation vector."""
    rot = Pose((0.0, 0.0, 0.0), (0.0, math.radians(theta_deg), 0.0)) @ Pose((0.0, 0.0, 0.0), DOWN)
    return rot.rotvec


def kinds(entries: list[dict]) -> list[str]:
    return [e["kind"] for e in entries if e["kind"] not in ("dashboard", "rtde_output_setup", "program")]


def test_moves_arrive_in_metres_and_radians_after_the_tcp(emu: UrEmulator) -> None:
    targets = [Pose((600.0, 50.0, 250.0), tilted(10.0)), Pose((700.0, -80.0, 300.0), tilted(-6.5))]
    with UrArm(config(emu.host, payload_kg=1.2, payload_cog_m=(0.0, 0.0, 0.06)), SAFETY) as arm:
        # the profile's TCP, 180 mm below the flange, is what the controller now reports
        assert Pose.from_ur(emu.state()["pose"]).distance_mm(Pose((660.0, 0.0, 350.0), DOWN)) < 1e-6
        for target in targets:
            arm.move_to(target, speed_mm_s=100.0, accel_mm_s2=500.0)
            assert arm.read_pose().distance_mm(target) <= 1.0  # arrived, as UrArm judges it
        final = emu.state()
    log = emu.log()
    done = kinds(log)
    # The control script's TCP and payload are the profile's before anything moves.
    first_move = done.index("moveL")
    assert "setTcp" in done[:first_move] and "setPayload" in done[:first_move]
    assert [e["tcp"] for e in log if e["kind"] == "setTcp"][-1] == list(TCP)
    assert [(e["mass"], e["cog"]) for e in log if e["kind"] == "setPayload"] == [(1.2, [0.0, 0.0, 0.06])]
    moves = [e for e in log if e["kind"] == "moveL"]
    checks = [e for e in log if e["kind"] == "isPoseWithinSafetyLimits"]
    assert len(moves) == len(checks) == 2
    for move, check, target in zip(moves, checks, targets):
        assert move["problems"] == [] and move["tcp"] == list(TCP)
        got = Pose.from_ur(move["pose"])
        assert got.distance_mm(target) < 0.01 and got.angle_to_deg(target) < 0.01
        assert check["pose"] == move["pose"] and check["t"] < move["t"]
        assert move["speed"] == pytest.approx(0.1) and move["accel"] == pytest.approx(0.5)
        assert move["asynchronous"] is True
    # The twin ended where it was told, never touching a limit.
    assert Pose.from_ur(final["pose"]).distance_mm(targets[-1]) < 1e-3
    assert "protective_stop" not in done and "safety_limit" not in done


def test_a_target_below_the_controllers_own_floor_is_refused_before_it_is_sent() -> None:
    # The controller's safety plane sits higher than the profile's table: the robot's own
    # isPoseWithinSafetyLimits refuses what the profile allows, and nothing moves.
    with UrEmulator(flange_pose=FLANGE, floor_z_m=0.28) as emu:
        with UrArm(config(emu.host), SAFETY) as arm:
            with pytest.raises(SafetyStop, match=r"refusing move to \(600\.0, 0\.0, 200\.0\) mm: "
                                                 r"outside the robot's safety limits"):
                arm.move_to(Pose((600.0, 0.0, 200.0), DOWN), speed_mm_s=100.0, accel_mm_s2=500.0)
            arm.move_to(Pose((600.0, 0.0, 300.0), DOWN), speed_mm_s=100.0, accel_mm_s2=500.0)
        log = emu.log()
    answers = [(e["pose"][2], e["answer"]) for e in log if e["kind"] == "isPoseWithinSafetyLimits"]
    assert answers == [(pytest.approx(0.2), False), (pytest.approx(0.3), True)]
    assert [e["pose"][2] for e in log if e["kind"] == "moveL"] == [pytest.approx(0.3)]


@pytest.mark.parametrize("fault, error, match", [
    ("protective_stop", SafetyStop, "protective stop during move"),
    ("emergency_stop", SafetyStop, "emergency stop during move"),
    ("stop_program", HardwareError, "control script stopped during the move"),
])
def test_a_stop_mid_move_is_a_fault_and_nothing_moves_after(emu: UrEmulator, fault: str,
                                                           error: type[Exception], match: str) -> None:
    target = Pose((600.0, 100.0, 300.0), DOWN)
    with UrArm(config(emu.host), SAFETY) as arm:
        emu.arm(fault, on_move=1, at_fraction=0.3)
        with pytest.raises(error, match=match):
            arm.move_to(target, speed_mm_s=100.0, accel_mm_s2=500.0)
        stopped = emu.state()
        with pytest.raises((SafetyStop, HardwareError)):
            arm.move_to(Pose((650.0, 0.0, 300.0), DOWN), speed_mm_s=100.0, accel_mm_s2=500.0)
        after = emu.state()
    # The arm stopped part way and stayed there.
    assert not stopped["moving"] and after["pose"] == stopped["pose"]
    assert Pose.from_ur(stopped["pose"]).distance_mm(target) > 10.0
    assert after["moves_started"] == 1


def test_a_connection_lost_mid_move_is_a_fault_at_once_and_no_command_is_sent_on_it(emu: UrEmulator) -> None:
    target = Pose((600.0, 100.0, 250.0), DOWN)  # 3 s at 50 mm/s
    arm = UrArm(config(emu.host), SAFETY)
    try:
        emu.arm("drop_and_refuse", on_move=1, at_fraction=0.1)
        with pytest.raises(HardwareError, match="connection was lost during the move"):
            arm.move_to(target, speed_mm_s=50.0, accel_mm_s2=500.0)
        raised_at = time.monotonic() - emu.t0
        still_moving = emu.state()["moving"]
        with pytest.raises(HardwareError, match="cannot send a stop: the connection was lost"):
            arm.stop()
    finally:
        arm.close()
    log = emu.log()
    dropped = next(e["t"] for e in log if e["kind"] == "drop_and_refuse")
    # Noticed while the arm was still on its way (the controller goes on with the move it was
    # given), not at the move's deadline.
    assert dropped < raised_at and still_moving
    assert [e["kind"] for e in log if e["t"] > dropped and e["kind"] != "at_rest"] == []


def test_a_stalled_stream_mid_move_is_a_fault_and_no_command_is_sent_on_it(emu: UrEmulator) -> None:
    target = Pose((600.0, 100.0, 250.0), DOWN)
    arm = UrArm(config(emu.host), SAFETY)
    try:
        emu.arm("stall", on_move=1, at_fraction=0.1)
        with pytest.raises(HardwareError, match=r"RTDE stream stalled during the move .* \(no data for"):
            arm.move_to(target, speed_mm_s=100.0, accel_mm_s2=500.0)
        with pytest.raises(HardwareError, match="cannot send a stop"):
            arm.stop()
        stalled = [e for e in emu.log() if e["kind"] == "stall"][0]["t"]
        sent = [e["kind"] for e in emu.log() if e["t"] > stalled and e["kind"] not in ("at_rest", "dashboard",
                                                                                         "rtde_output_setup")]
    finally:
        # ur_rtde's disconnect waits for its reconnect, which waits for data: a controller that
        # never answers again would hang it (ur_rtde 1.6.5), so the stream resumes first.
        emu.inject("resume_stream")
        arm.close()
    assert "stopl" not in sent and "moveL" not in sent


def test_remote_control_off_is_refused_at_connect_with_the_reason() -> None:
    with UrEmulator(flange_pose=FLANGE, remote_control=False) as emu:
        with pytest.raises(HardwareError, match="Please enable remote control on the robot"):
            UrArm(config(emu.host), SAFETY)
        assert "moveL" not in kinds(emu.log())


def test_a_control_script_that_never_starts_is_a_clear_connect_error() -> None:
    with UrEmulator(flange_pose=FLANGE, run_programs=False) as emu:
        with pytest.raises(HardwareError, match=r"RTDE control at .*: the controller answers RTDE but the "
                                                r"connection did not complete within 3 s; ur_rtde waits up to "
                                                r"5 s for its control script to start"):
            UrArm(config(emu.host, connect_timeout_s=3.0), SAFETY)
        log = emu.log()
    assert [e["kind"] for e in log if e["kind"].startswith("program")] == ["program", "program_refused"]


@pytest.mark.parametrize("version, hz", [("3.15.7.106331", 125.0), ("5.12.2.1101534", 500.0)])
def test_the_rtde_frequency_follows_the_controller_generation(version: str, hz: float) -> None:
    with UrEmulator(flange_pose=FLANGE, version=version) as emu:
        with UrArm(config(emu.host), SAFETY) as arm:
            arm.move_to(Pose((650.0, 0.0, 330.0), DOWN), speed_mm_s=100.0, accel_mm_s2=500.0)
        setups = [e for e in emu.log() if e["kind"] == "rtde_output_setup"]
    assert setups and {e["frequency"] for e in setups} == {hz}
    assert all(e["accepted"] for e in setups)


def test_a_frequency_above_a_cb3s_is_refused_within_the_connect_timeout() -> None:
    with UrEmulator(flange_pose=FLANGE, version="3.15.7.106331") as emu:
        with pytest.raises(HardwareError, match="did not complete within 1 s"):
            UrArm(config(emu.host, rtde_frequency_hz=500.0, connect_timeout_s=1.0), SAFETY)
        setups = [e for e in emu.log() if e["kind"] == "rtde_output_setup"]
    assert setups and not any(e["accepted"] for e in setups)


@pytest.mark.parametrize("signal, domain, scale", [("0-10V", 1, 1.0), ("0-5V", 1, 0.5), ("4-20mA", 0, 1.0)])
def test_analog_regulators_write_the_ratio_in_the_signals_domain(emu: UrEmulator, signal: str,
                                                                 domain: int, scale: float) -> None:
    cfg = RegulatorConfig("ur_analog", 0.40, (0.001, 0.5), 0.01, None,
                          UrAnalogSettings(host=emu.host, outputs=(1, 0), signal=signal))
    with UrAnalogRegulators(cfg, connect_timeout_s=10.0) as regs:
        regs.set_pressure(1, 0.15)  # finger #1 on output 1
        regs.set_pressure(2, 0.30)  # finger #2 on output 0
        # RTDE inputs are not acknowledged: wait until both have arrived
        emu.wait_for(lambda st: len([e for e in emu.log("analog_out")]) >= 4, what="four writes")
    emu.wait_for(lambda st: len(emu.log("analog_out")) >= 6, what="the vent on close")
    writes = [(e["output"], e["value"], e["domain"]) for e in emu.log("analog_out")]
    kind = "voltage" if domain else "current"
    assert writes == [(1, 0.0, kind), (0, 0.0, kind),                        # vented on open
                      (1, pytest.approx(scale * 0.15 / 0.5), kind),
                      (0, pytest.approx(scale * 0.30 / 0.5), kind),
                      (1, 0.0, kind), (0, 0.0, kind)]                        # vented on close


def test_analog_regulators_read_their_monitors_on_the_analog_inputs(emu: UrEmulator) -> None:
    cfg = RegulatorConfig("ur_analog", 0.40, (0.001, 0.5), 0.01, None,
                          UrAnalogSettings(host=emu.host, outputs=(0, 1), signal="0-10V",
                                           monitor_inputs=(1, 0), monitor_signal="1-5V"))
    emu.request("set", analog_in=[3.0, 2.2])  # volts on analog inputs 0 and 1
    with UrAnalogRegulators(cfg, connect_timeout_s=10.0) as regs:
        # finger #1's monitor on input 1, finger #2's on input 0: (V - 1) / 4 of 0.5 MPa
        assert regs.read_pressure(1) == pytest.approx(0.15)
        assert regs.read_pressure(2) == pytest.approx(0.25)


def test_a_second_controller_client_holding_the_registers_is_a_clear_connect_error(emu: UrEmulator) -> None:
    import rtde_control

    holder = rtde_control.RTDEControlInterface(emu.host)  # another program drives the robot
    try:
        with pytest.raises(HardwareError, match="RTDE control at .*: One of the RTDE input registers are already in use"):
            UrArm(config(emu.host), SAFETY)
    finally:
        holder.disconnect()
    assert "moveL" not in kinds(emu.log())
