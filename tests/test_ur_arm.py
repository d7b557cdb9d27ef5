"""UrArm against the recording fake controller: units, limits checked before sending, stops."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexflip_cli.backends.hw_config import ArmConfig, SafetyConfig
from flexflip_cli.backends import ur as ur_module
from flexflip_cli.backends.ur import UrArm, check_pose_limits
from flexflip_cli.errors import HardwareError, Interrupted, SafetyStop
from flexflip_cli.geometry import Pose
from flexflip_cli.runner import StopControl
from tests.fakes.fake_rtde import FakeUr
from tests.helpers import timed

SAFETY = SafetyConfig((-900.0, -900.0, -50.0), (900.0, 200.0, 600.0), -20.0, 100.0)
CONFIG = ArmConfig(host="192.168.1.10", connect_timeout_s=1.0, speed_mm_s=100.0,
                   accel_mm_s2=300.0, approach_speed_mm_s=20.0,
                   tcp_offset=(0.0, 0.0, 0.185, 0.0, 0.0, 0.0))
DOWN = (math.pi, 0.0, 0.0)
GOOD = Pose((300.0, -400.0, 200.0), DOWN)


def connect(ur: FakeUr) -> UrArm:
    return UrArm(CONFIG, SAFETY, control_factory=ur.control, receive_factory=ur.receive)


def moves(ur: FakeUr) -> list[tuple[object, ...]]:
    return [args for name, args in ur.calls if name == "moveL"]


def test_connect_sets_the_tcp_offset_and_default_frequency() -> None:
    ur = FakeUr()
    connect(ur)
    assert ur.calls[:3] == [
        ("RTDEReceiveInterface", ("192.168.1.10", -1.0)),
        ("RTDEControlInterface", ("192.168.1.10", -1.0)),
        ("setTcp", ([0.0, 0.0, 0.185, 0.0, 0.0, 0.0],)),
    ]


def test_connect_sets_the_payload_after_the_tcp_when_the_profile_gives_one() -> None:
    ur = FakeUr()
    cfg = dataclasses.replace(CONFIG, payload_kg=1.2, payload_cog_m=(0.0, 0.0, 0.06))
    UrArm(cfg, SAFETY, control_factory=ur.control, receive_factory=ur.receive)
    assert ur.calls[2:4] == [("setTcp", ([0.0, 0.0, 0.185, 0.0, 0.0, 0.0],)),
                             ("setPayload", (1.2, [0.0, 0.0, 0.06]))]
    ur = FakeUr()
    UrArm(dataclasses.replace(CONFIG, payload_kg=0.8), SAFETY, control_factory=ur.control,
          receive_factory=ur.receive)
    assert ("setPayload", (0.8, [])) in ur.calls  # the controller keeps its centre of gravity
    ur = FakeUr()
    connect(ur)
    assert "setPayload" not in ur.names()


def test_move_converts_to_metres_only_at_the_boundary() -> None:
    ur = FakeUr()
    arm = connect(ur)
    arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    (pose, speed, accel, asynchronous), = moves(ur)
    assert pose == pytest.approx([0.3, -0.4, 0.2, math.pi, 0.0, 0.0])
    # Asynchronous, so that Python watches the move and can stop it (see below).
    assert (speed, accel, asynchronous) == (pytest.approx(0.05), pytest.approx(0.25), True)
    assert arm.read_pose().distance_mm(GOOD) < 1e-9
    # The robot's own limits were asked about exactly this target before the move.
    names = ur.names()
    assert names.index("isPoseWithinSafetyLimits") < names.index("moveL")


@pytest.mark.parametrize(
    ("pose", "why"),
    [
        (Pose((950.0, 0.0, 200.0), DOWN), "x = 950.0 mm outside the workspace"),
        (Pose((300.0, 250.0, 200.0), DOWN), "y = 250.0 mm outside the workspace"),
        (Pose((300.0, 0.0, 60.0), DOWN), "TCP 80.0 mm over the table, below the minimum 100"),
    ],
)
def test_targets_outside_the_profile_are_never_sent(pose: Pose, why: str) -> None:
    ur = FakeUr()
    arm = connect(ur)
    with pytest.raises(SafetyStop, match=why):
        arm.move_to(pose, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert moves(ur) == []


def test_speed_above_the_profile_is_refused() -> None:
    ur = FakeUr()
    with pytest.raises(SafetyStop, match="speed 500 mm/s outside"):
        connect(ur).move_to(GOOD, speed_mm_s=500.0, accel_mm_s2=250.0)
    assert moves(ur) == []


def test_robot_safety_limits_refuse_before_sending() -> None:
    ur = FakeUr(unsafe_poses=True)
    arm = connect(ur)
    assert not arm.is_pose_safe(GOOD)
    with pytest.raises(SafetyStop, match="outside the robot's safety limits"):
        arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert moves(ur) == []


def test_protective_stop_during_a_move_stops_and_raises_safety_stop() -> None:
    ur = FakeUr(protective_stop_on_move=True)
    arm = connect(ur)
    with pytest.raises(SafetyStop, match="protective stop during move") as err:
        arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert not err.value.recoverable
    assert ur.names()[-1] == "stopL"
    status = arm.status()
    assert status.protective_stopped and status.safety_mode == "PROTECTIVE_STOP"


def test_a_stopped_arm_refuses_to_move_at_all() -> None:
    ur = FakeUr(emergency_stopped=True)
    arm = connect(ur)
    with pytest.raises(SafetyStop, match="emergency stop"):
        arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert moves(ur) == []
    assert arm.status().safety_mode == "ROBOT_EMERGENCY_STOP"


def test_link_drop_during_a_move_is_a_recoverable_hardware_error_after_stopping() -> None:
    ur = FakeUr(move_raises=True)
    arm = connect(ur)
    with pytest.raises(HardwareError, match="moveL failed") as err:
        arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert err.value.recoverable and not isinstance(err.value, SafetyStop)
    assert ur.names()[-1] == "stopL"


def test_status_and_close() -> None:
    ur = FakeUr()
    arm = connect(ur)
    s = arm.status()
    assert (s.connected, s.protective_stopped, s.safety_mode, s.robot_mode) == (
        True, False, "NORMAL", "RUNNING")
    arm.stop()
    assert ur.calls[-1] == ("stopL", (10.0, False))
    arm.close()
    arm.close()
    assert ur.names().count("control.disconnect") == 1
    assert ur.names().count("receive.disconnect") == 1
    assert not arm.status().connected
    with pytest.raises(HardwareError, match="closed"):
        arm.read_pose()


def test_failed_control_connect_closes_the_receive_interface() -> None:
    ur = FakeUr()

    def refuse(host: str, frequency: float) -> None:
        raise RuntimeError("RTDE control script failed to start")

    with pytest.raises(HardwareError, match="script failed to start"):
        UrArm(CONFIG, SAFETY, control_factory=refuse, receive_factory=ur.receive)
    assert "receive.disconnect" in ur.names()


coords = st.floats(-1200.0, 1200.0, allow_nan=False)


@given(coords, coords, coords)
def test_check_pose_limits_is_empty_exactly_inside_the_allowed_box(x: float, y: float,
                                                                   z: float) -> None:
    inside = (-900 <= x <= 900 and -900 <= y <= 200 and z <= 600 and z - (-20.0) >= 100)
    assert (check_pose_limits(Pose((x, y, z), DOWN), SAFETY) == []) == inside


def _after_moveL(ur: FakeUr) -> list[str]:
    names = ur.names()
    return names[names.index("moveL") + 1:]


def test_second_ctrl_c_stops_the_arm_in_the_middle_of_a_move() -> None:
    """The move is watched from Python, so the signal is acted on at once, not on arrival."""
    ur = FakeUr(move_time_s=5.0)  # 100 mm down, taking 5 s
    arm = connect(ur)
    control = StopControl(notify=lambda _msg: None)

    def press_ctrl_c_twice() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    timer = threading.Timer(0.3, press_ctrl_c_twice)
    with control.installed(), timed() as t:
        timer.start()
        with pytest.raises(Interrupted):
            arm.move_to(GOOD, speed_mm_s=20.0, accel_mm_s2=250.0)
    timer.join()
    assert t.within(0.3 + 0.05), t  # stopped at the signals, not at arrival 5 s on
    assert "stopL" in _after_moveL(ur)
    z = arm.read_pose().t_mm[2]
    assert 200.0 + 1.0 < z < 300.0 - 1.0  # stopped part-way, not at either end
    assert ur.motion is None


def test_a_stalled_move_times_out_and_stops_the_arm(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ur_module, "_MOVE_SLACK_S", 0.2)
    ur = FakeUr(move_time_s=0.1, stall_moves=True)
    arm = connect(ur)
    near = Pose((300.0, -400.0, 299.0), DOWN)  # 1 mm: budget 2 × (1/50 + 50/250) + 0.2 s
    with timed() as t, pytest.raises(HardwareError, match="did not complete"):
        arm.move_to(near, speed_mm_s=50.0, accel_mm_s2=250.0)
    budget_s = 2 * (1 / 50 + 50 / 250) + 0.2
    assert budget_s * 0.95 <= t.elapsed_s and t.within(budget_s), t
    assert "stopL" in _after_moveL(ur)


def test_a_move_waits_for_arrival() -> None:
    ur = FakeUr(move_time_s=0.3)
    arm = connect(ur)
    t0 = time.monotonic()
    arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=250.0)
    assert time.monotonic() - t0 >= 0.3
    assert arm.read_pose().distance_mm(GOOD) < 1e-9 and "stopL" not in _after_moveL(ur)


def test_a_slow_pure_rotation_is_given_the_time_its_angle_needs(monkeypatch: pytest.MonkeyPatch) -> None:
    """moveL runs a rotation at v rad/s: 10° at 20 mm/s takes ~9 s, not the 0 s its distance says."""
    monkeypatch.setattr(ur_module, "_MOVE_SLACK_S", 0.0)
    ur = FakeUr(move_time_s=0.5)
    arm = connect(ur)
    start = arm.read_pose()
    turned = start @ Pose((0.0, 0.0, 0.0), (0.0, 0.0, math.radians(10.0)))  # 10° about the tool axis
    assert start.distance_mm(turned) == 0.0 and start.angle_to_deg(turned) > 9.0
    arm.move_to(turned, speed_mm_s=20.0, accel_mm_s2=250.0)
    assert arm.read_pose().angle_to_deg(turned) < 1e-4 and "stopL" not in _after_moveL(ur)


def test_a_stopped_program_is_a_fault_unless_the_receive_stream_then_shows_a_safety_stop() -> None:
    # The control interface's stream shows the program paused a package before the receive
    # stream shows the protective stop that paused it: that is still a protective stop.
    ur = FakeUr(move_time_s=5.0)
    arm = connect(ur)
    rx = arm.receive
    stamp = rx.getTimestamp
    reads = 0

    def late_stop() -> float:
        nonlocal reads
        reads += 1
        if reads == 3:
            ur.protective_stopped = True
        return stamp()

    rx.getTimestamp = late_stop
    ur.program_running = False
    with pytest.raises(SafetyStop, match="protective stop during move"):
        arm.move_to(GOOD, speed_mm_s=50.0, accel_mm_s2=100.0)
    ur.protective_stopped = False
    with pytest.raises(HardwareError, match="the control script stopped during the move"):
        arm.move_to(GOOD.offset(10.0), speed_mm_s=50.0, accel_mm_s2=100.0)
