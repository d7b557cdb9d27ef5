"""check_arm and check_regulators against absent, silent and answering devices."""

from __future__ import annotations

import dataclasses

import pytest

from flexflip_cli.backends.check import CheckReport, check_arm, check_regulators
from flexflip_cli.backends.hw_config import (
    ArmConfig,
    RegulatorConfig,
    SafetyConfig,
    SerialSettings,
    UrAnalogSettings,
)
from tests.fakes.fake_rtde import FakeUr
from tests.fakes.listeners import tcp_listener, unused_loopback_host
from tests.fakes.serial_fakes import PtyBridge, pty_bridge
from tests.helpers import interpreter_start, timed

# What the connection-check child imports before its connect timeout starts.
REHEARSAL_IMPORTS = ("flexflip_cli.backends.ur", "rtde_control", "rtde_io", "rtde_receive")

SAFETY = SafetyConfig((-900.0, -900.0, -50.0), (900.0, 200.0, 600.0), -20.0, 100.0)


def test_arm_nothing_listening() -> None:
    host = unused_loopback_host()
    with timed() as t:
        report = check_arm(ArmConfig(host=host, connect_timeout_s=1.0))
    assert t.within(0.0), t  # refused at once: no wait for the timeout
    assert report == CheckReport("arm", False,
                                 (f"nothing listening at {host}:30004 (connection refused)",))
    assert report.render() == (f"arm: FAILED: nothing listening at {host}:30004 "
                               "(connection refused)")


def test_arm_silent_listener_within_timeout_plus_one_second() -> None:
    with tcp_listener("silent") as host:
        with timed() as t:
            report = check_arm(ArmConfig(host=host, connect_timeout_s=0.8))
    assert 0.8 * 0.95 <= t.elapsed_s and t.within(0.8), t
    assert not report.ok
    assert report.lines == (f"no RTDE answer from {host}:30004 within 0.8 s",)


def test_arm_found_reports_modes_and_tcp_and_moves_nothing() -> None:
    ur = FakeUr(tcp_pose=[0.3, -0.4, 0.3, 3.1416, 0.0, 0.0])
    report = check_arm(ArmConfig(host=ur.host), SAFETY, receive_factory=ur.receive)
    assert report.ok
    assert report.lines == (
        "connected to 192.168.1.10:30004", "robot mode RUNNING", "safety mode NORMAL",
        "TCP at (300.0, -400.0, 300.0) mm", "TCP inside the profile's limits",
    )
    assert ur.names() == ["RTDEReceiveInterface", "receive.disconnect"]


def test_arm_in_protective_stop_is_not_ok() -> None:
    ur = FakeUr(protective_stopped=True)
    report = check_arm(ArmConfig(host=ur.host), receive_factory=ur.receive)
    assert not report.ok
    assert "safety mode PROTECTIVE_STOP" in report.lines
    assert report.lines[-1] == "protective stop: clear it on the pendant"


def serial_config(port: str) -> RegulatorConfig:
    return RegulatorConfig("serial", 0.35, serial=SerialSettings(port=port, timeout_s=0.3))


def test_regulators_on_a_bridge_that_speaks_the_protocol() -> None:
    bridge = PtyBridge()
    with pty_bridge(bridge) as name:
        report = check_regulators(serial_config(name))
    assert report.ok, report.lines
    assert report.lines == (
        f"serial bridge on {name}: itvbridge 1.2 (2 channels)",
        "channel 1 readback 0.000 MPa after vent",
        "channel 2 readback 0.000 MPa after vent",
        "limit 0.35 MPa",
    )
    assert bridge.received == ["VENT", "ID?", "GET 1", "GET 2", "VENT"]


@pytest.mark.parametrize(
    ("mode", "line"),
    [("err", "regulators: 'VENT' answered ERR overpressure alarm"),
     ("silent", "regulators: timeout: no reply to 'VENT'"),
     ("partial", "regulators: timeout: no reply to 'VENT'")],
)
def test_regulators_that_fail_are_reported_as_such(mode: str, line: str) -> None:
    with pty_bridge(PtyBridge(mode=mode)) as name:
        with timed() as t:
            report = check_regulators(serial_config(name))
    assert t.within(2 * 0.3), t  # at most the first command and the vent on the way out time out
    assert not report.ok
    assert report.lines[-1].startswith(line)


def test_regulators_err_on_get_keeps_what_was_found() -> None:
    with pty_bridge(PtyBridge(mode="err", err_on=("GET",))) as name:
        report = check_regulators(serial_config(name))
    assert not report.ok
    assert report.lines == (f"serial bridge on {name}: itvbridge 1.2 (2 channels)",
                            "regulators: 'GET 1' answered ERR overpressure alarm")


def test_regulators_missing_port() -> None:
    report = check_regulators(serial_config("/dev/flexflip-no-such-port"))
    assert not report.ok and "cannot open /dev/flexflip-no-such-port" in report.lines[0]


def test_regulators_on_ur_analog_outputs() -> None:
    ur = FakeUr(analog_in=[1.0, 1.0])
    cfg = RegulatorConfig("ur_analog", 0.35, ur_analog=UrAnalogSettings(
        host=ur.host, signal="0-10V", monitor_inputs=(0, 1)))
    report = check_regulators(cfg, io_factory=ur.io, receive_factory=ur.receive)
    assert report.ok
    assert report.lines[1:] == ("channel 1 readback 0.000 MPa after vent",
                                "channel 2 readback 0.000 MPa after vent", "limit 0.35 MPa")
    no_monitor = dataclasses.replace(cfg, ur_analog=dataclasses.replace(
        cfg.ur_analog, monitor_inputs=None))
    report = check_regulators(no_monitor, io_factory=ur.io)
    assert report.lines[1] == "channel 1 readback none (no monitor input)"


def test_regulators_ur_analog_silent_controller() -> None:
    with tcp_listener("silent") as host:
        cfg = RegulatorConfig("ur_analog", 0.35,
                              ur_analog=UrAnalogSettings(host=host, signal="4-20mA"))
        with timed() as t:
            report = check_regulators(cfg, connect_timeout_s=0.5)
    assert 0.5 * 0.95 <= t.elapsed_s and t.within(0.5), t
    assert report.lines == (f"no RTDE answer from {host}:30004 within 0.5 s",)


@pytest.mark.slow
def test_arm_and_ur_analog_on_a_controller_that_stalls_after_the_handshake() -> None:
    """ur_rtde would wait for ever, holding the GIL; the rehearsal in a child is killed instead."""
    child_start = interpreter_start(*REHEARSAL_IMPORTS)
    with tcp_listener("rtde") as host:
        with timed(child_start) as arm_t:
            report = check_arm(ArmConfig(host=host, connect_timeout_s=0.5))
        cfg = RegulatorConfig("ur_analog", 0.35, ur_analog=UrAnalogSettings(host=host, signal="4-20mA"))
        with timed(child_start) as reg_t:
            regulators = check_regulators(cfg, connect_timeout_s=0.5)
    # One child each, started (not timed by the check) and then given the timeout.
    assert 0.5 <= arm_t.elapsed_s and arm_t.within(0.5, baselines=3), arm_t
    assert 0.5 <= reg_t.elapsed_s and reg_t.within(0.5, baselines=3), reg_t
    assert not report.ok and "answers RTDE but the connection did not complete" in report.lines[-1]
    assert not regulators.ok and "RTDE io at" in regulators.lines[-1]


def _paper_profile():
    from pathlib import Path

    from flexflip_cli.profile import load_profile

    return load_profile(Path(__file__).resolve().parents[1] / "hardware_profiles" / "paper_ur10.toml")


def test_move_check_goes_to_the_observe_pose_and_back_then_stops() -> None:
    from flexflip_cli.backends.devices_check import move_check
    from flexflip_cli.backends.ur import UrArm

    ur = FakeUr(tcp_pose=[0.6, 0.05, 0.4, 3.14159, 0.0, 0.0])
    prof = _paper_profile()

    def connect(cfg, safety):
        return UrArm(cfg, safety, control_factory=ur.control, receive_factory=ur.receive)

    report = move_check(prof, CheckReport("arm", True, ("connected",)), connect)
    assert report == CheckReport("arm", True, ("connected", "moved to the observe pose and back"))
    targets = [args[0] for name, args in ur.calls if name == "moveL"]
    assert targets == [pytest.approx([0.66, 0.0, 0.35, 3.14159, 0.0, 0.0], abs=1e-5),
                       pytest.approx([0.6, 0.05, 0.4, 3.14159, 0.0, 0.0], abs=1e-5)]
    # Every target was checked by the robot first; the arm is stopped and released at the end.
    names = ur.names()
    assert names.count("isPoseWithinSafetyLimits") == 2
    assert names[-3:] == ["stopL", "control.disconnect", "receive.disconnect"]


def test_move_check_refuses_a_start_outside_the_profile_and_says_why() -> None:
    from flexflip_cli.backends.devices_check import move_check
    from flexflip_cli.backends.ur import UrArm

    ur = FakeUr(tcp_pose=[0.6, 0.05, 0.08, 3.14159, 0.0, 0.0])  # 80 mm over the table: too low
    report = move_check(_paper_profile(), CheckReport("arm", True, ("connected",)),
                        lambda cfg, safety: UrArm(cfg, safety, control_factory=ur.control, receive_factory=ur.receive))
    assert not report.ok
    assert report.lines[-1].startswith("move check failed: refusing move to (600.0, 50.0, 80.0) mm")
    # It went to the observe pose, then refused the way back down: one move only.
    assert [name for name, _ in ur.calls].count("moveL") == 1
