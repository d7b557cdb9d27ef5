"""The UR emulator's kinematic twin and register protocol on their own (no sockets, no ur_rtde):
the trapezoidal profile, stops, the controller's safety limits, the unit checks, the async status
register and the dashboard's answers."""

from __future__ import annotations

import math

import pytest

from tests.fakes.ur_emulator import (
    CMD,
    PAUSED,
    PLAYING,
    PROTECTIVE_STOP,
    Controller,
    Motion,
    compose,
    inverse,
)

DOWN = (math.pi, 0.0, 0.0)


def test_a_move_follows_a_trapezoid_at_the_commanded_speed_and_acceleration() -> None:
    m = Motion((0.5, 0.0, 0.3, *DOWN), (0.6, 0.0, 0.3, *DOWN), 0.1, 0.5, t0=0.0)
    # 0.2 s to reach 0.1 m/s over 10 mm, 0.8 s at speed, 0.2 s to stop: 1.2 s for 0.1 m
    assert m.state(0.2) == pytest.approx((0.01, 0.1))
    assert m.state(0.6) == pytest.approx((0.05, 0.1))
    assert m.state(1.2) == pytest.approx((0.1, 0.0))
    assert not m.done(1.1) and m.done(1.2001)
    speeds = [m.state(k * 0.01)[1] for k in range(130)]
    assert max(speeds) == pytest.approx(0.1) and min(speeds) >= 0.0
    pose, vel = m.pose(0.6)
    assert pose[:3] == pytest.approx((0.55, 0.0, 0.3)) and vel[:3] == pytest.approx((0.1, 0.0, 0.0))


def test_a_short_move_never_reaches_its_speed() -> None:
    m = Motion((0.5, 0.0, 0.3, *DOWN), (0.502, 0.0, 0.3, *DOWN), 0.25, 1.0, t0=0.0)
    top = math.sqrt(0.001 / 1.0) * 1.0  # half the path accelerating
    assert m.state(math.sqrt(0.001))[1] == pytest.approx(top) and top < 0.25
    assert m.state(1.0) == pytest.approx((0.002, 0.0))


def test_a_stop_decelerates_at_the_commanded_rate() -> None:
    m = Motion((0.5, 0.0, 0.3, *DOWN), (0.9, 0.0, 0.3, *DOWN), 0.2, 1.0, t0=0.0)
    s0, v0 = m.state(1.0)
    m.stop(1.0, 10.0)
    assert m.state(1.0 + v0 / 10.0) == pytest.approx((s0 + v0 * v0 / 20.0, 0.0))
    assert m.done(1.0 + v0 / 10.0 + 1e-6)


def test_a_rotation_only_move_uses_the_speed_in_radians() -> None:
    tilted = compose((0.5, 0.0, 0.3, 0.0, 0.2, 0.0), (0.0, 0.0, 0.0, *DOWN))
    m = Motion((0.5, 0.0, 0.3, *DOWN), tilted, 0.1, 0.5, t0=0.0)
    assert m.length == pytest.approx(0.2)


def test_poses_compose_and_invert() -> None:
    a = (0.1, -0.2, 0.3, 0.3, -0.1, 2.0)
    assert compose(a, inverse(a)) == pytest.approx((0.0,) * 6, abs=1e-12)
    tool = compose((0.66, 0.0, 0.53, *DOWN), (0.0, 0.0, 0.18, 0.0, 0.0, 0.0))
    assert tool[:3] == pytest.approx((0.66, 0.0, 0.35))


def running_controller(**options: object) -> Controller:
    ctl = Controller({"flange_pose": [0.6, 0.0, 0.4, *DOWN], **options})
    ctl.run_program("def rtde_control():\n  pass\nend\n")
    assert ctl.runtime_state == PLAYING and ctl.out_int[0] == 1
    return ctl


def command(ctl: Controller, cmd: int, *doubles: float, ints: tuple[int, ...] = (), t: float = 0.0) -> None:
    ctl.in_values = {"input_int_register_0": cmd,
                     **{f"input_int_register_{i + 1}": v for i, v in enumerate(ints)},
                     **{f"input_double_register_{i}": v for i, v in enumerate(doubles)}}
    ctl._script_cycle(t)


def test_the_register_protocol_says_ready_done_and_the_async_state() -> None:
    ctl = running_controller()
    command(ctl, CMD["MOVEL"], 0.6, 0.1, 0.4, *DOWN, 0.1, 0.5, ints=(1,))
    assert ctl.out_int[0] == 2  # done with the command: the move runs on
    status = ctl.out_int[2]
    assert status & (1 << 15) and (status >> 24) & 0x7F == 1  # running, operation 1
    command(ctl, CMD["NO_CMD"])
    assert ctl.out_int[0] == 1  # ready for the next
    command(ctl, CMD["IS_STEADY"])
    assert ctl.out_int[1] == 0
    ctl._advance(10.0)
    assert not ctl.out_int[2] & (1 << 15) and ctl.motion is None  # finished
    assert ctl.pose_now[:3] == pytest.approx((0.6, 0.1, 0.4))


def test_a_move_that_would_cross_the_floor_stops_there_with_a_protective_stop() -> None:
    ctl = running_controller(floor_z_m=0.3)
    command(ctl, CMD["MOVEL"], 0.6, 0.0, 0.2, *DOWN, 0.1, 0.5, ints=(1,))
    for k in range(1, 300):
        ctl._advance(k * 0.01)
    assert ctl.safety_mode == PROTECTIVE_STOP and ctl.runtime_state == PAUSED
    assert ctl.motion is None and ctl.pose_now[2] >= 0.3
    assert ctl.pose_now[2] < 0.301  # stopped at the plane, within one cycle
    assert [e["kind"] for e in ctl.log][-2:] == ["safety_limit", "protective_stop"]


def test_millimetres_and_degrees_are_flagged() -> None:
    ctl = running_controller(reach_m=1.3)
    command(ctl, CMD["MOVEL"], 600.0, 0.0, 300.0, 180.0, 0.0, 0.0, 100.0, 500.0, ints=(1,))
    move = [e for e in ctl.log if e["kind"] == "moveL"][-1]
    assert len(move["problems"]) == 4
    assert ctl.runtime_state != PLAYING  # beyond reach: the script fails, as a controller's does
    assert Controller.tcp_problems((0.0, 0.0, 180.0, 0.0, 0.0, 0.0)) == ["TCP offset longer than 0.5 m (mm?)"]


def test_set_tcp_moves_the_reported_tcp_not_the_flange() -> None:
    ctl = running_controller()
    command(ctl, CMD["SET_TCP"], 0.0, 0.0, 0.18, 0.0, 0.0, 0.0)
    assert ctl.pose_now[:3] == pytest.approx((0.6, 0.0, 0.22))
    assert ctl.tcp == (0.0, 0.0, 0.18, 0.0, 0.0, 0.0)


def test_the_dashboard_answers_as_the_documents_say() -> None:
    ctl = Controller({"version": "5.12.2.1101534", "remote_control": False})
    assert ctl.dashboard("PolyscopeVersion") == "URSoftware 5.12.2.1101534 (Dec 25 2026)"
    assert ctl.dashboard("is in remote control") == "false"
    assert ctl.dashboard("robotmode") == "Robotmode: RUNNING"
    assert ctl.dashboard("programState") == "STOPPED <unnamed>"
    ctl.inject("protective_stop")
    assert ctl.dashboard("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    assert ctl.dashboard("unlock protective stop") == "Protective stop releasing"
    assert ctl.dashboard("safetymode") == "Safetymode: NORMAL"
    assert ctl.dashboard("fly") == "could not understand: 'fly'"
    # not in remote control: a program sent over the network does not run
    ctl.run_program("def rtde_control():\nend\n")
    assert ctl.runtime_state != PLAYING
