"""An emulated UR controller on loopback that the installed ur_rtde connects to unmodified.

It speaks, on one loopback address of its own (127.a.b.c: all of 127/8 is loopback on Linux, and
ur_rtde dials fixed ports, so parallel emulators each take an address):

- RTDE on 30004 (UR's RTDE guide, protocol version 2): protocol negotiation, controller version,
  output and input recipe set-up, start/pause, data packages at the requested frequency;
- the dashboard server on 29999: the queries and commands ur_rtde and a lab send;
- the script interfaces on 30001-30003: a program sent there ("def name(): ... end") is run. A
  program that defines ur_rtde's control script is carried out as that script would: it reads the
  command from input_int_register_0 and its arguments from the input registers, writes
  "ready" (1) / "done" (2) to output_int_register_0, results to output_int_register_1 and the
  asynchronous-operation status to output_int_register_2 (the register protocol of ur_rtde's
  public control script, reimplemented here).

Behind it is a kinematic twin: the TCP moves on a straight line under a trapezoidal profile at
the commanded speed and acceleration (m, rad, m/s, m/s²), every command is recorded with its time,
and a move that would leave the workspace box or go below the floor raises a protective stop, as
a controller's safety configuration would. Targets are checked for unit mistakes (a translation
beyond the arm's reach, a rotation vector longer than pi, an implausible TCP offset).

Where the documents are silent, this is what was chosen:
- the twin is Cartesian: joint positions are reported as a fixed configuration, moveJ is recorded
  and finishes at once without moving the TCP;
- a protective stop pauses the running program (runtime state PAUSED); "unlock protective stop"
  clears the stop and leaves the program paused ("play" resumes it, a new program replaces it);
- an emergency stop stops the program and powers the arm off;
- a target beyond reach stops the program (a real controller's script fails on it);
- a requested output frequency above the controller's (125 Hz CB3, 500 Hz e-Series) is refused:
  the output set-up answers recipe id 0 and start answers failure;
- input data packages are applied whether or not the sender has started synchronisation (ur_rtde's
  IO interface never sends start);
- "stop" answers "Stopped" even when no program runs (ur_rtde stops its script, then sends "stop"
  and throws on any other answer);
- the controller's own state messages on 30001-30003 are not sent (ur_rtde never reads them).

Run as a process (ur_rtde's calls hold the GIL while they wait, so the emulator cannot share a
process with the client): `python -m tests.fakes.ur_emulator [--version 5.12.2] [--options JSON]`
prints one JSON line {"host": ...} once it listens, then answers JSON requests on stdin, one a
line: {"op": "log"}, {"op": "state"}, {"op": "inject", "fault": ...}, {"op": "arm", ...},
{"op": "quit"}. `UrEmulator` below starts and drives it.
"""

from __future__ import annotations

import json
import math
import os
import random
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORTS = 30004, 29999, (30001, 30002, 30003)

# RTDE package types (UR's RTDE guide)
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")

# runtime_state, robot_mode, safety_mode (UR's RTDE guide)
STOPPED, PLAYING, PAUSED = 1, 2, 4
POWER_OFF, IDLE, RUNNING = 3, 5, 7
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
# safety_status_bits
BIT_NORMAL, BIT_PROTECTIVE, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_STOPPED_SAFETY = 0, 2, 6, 7, 10
# robot_status_bits
BIT_POWER_ON, BIT_PROGRAM_RUNNING = 0, 1

# Command numbers of ur_rtde's register protocol (its RTDE::RobotCommand::Type).
CMD = {
    "NO_CMD": 0, "MOVEJ": 1, "MOVEJ_IK": 2, "MOVEL": 3, "SPEED_STOP": 15, "SET_PAYLOAD": 17,
    "SET_TCP": 29, "PROTECTIVE_STOP": 31, "STOPL": 33, "STOPJ": 34,
    "IS_POSE_WITHIN_SAFETY_LIMITS": 36, "IS_STEADY": 47, "STOP_SCRIPT": 255,
}
CMD_NAMES = {v: k for k, v in CMD.items()}

_FMT = {"DOUBLE": "d", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "BOOL": "?",
        "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}

_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "actual_digital_input_bits": "UINT64", "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32",
    "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "analog_io_types": "UINT32", "payload": "DOUBLE",
    "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
}
for _name in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
              "actual_qd", "actual_qdd", "actual_current", "actual_moment", "joint_control_output",
              "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose",
              "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench",
              "tcp_offset"):
    _OUTPUT_TYPES[_name] = "VECTOR6D"
for _i in range(48):
    _OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    _OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"

_INPUT_TYPES: dict[str, str] = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
}
for _i in range(48):
    _INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    _INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"

HOME_Q = (0.0, -1.571, 1.571, -1.571, -1.571, 0.0)


# -- rotations (rotation vectors and unit quaternions w, x, y, z) ---------------------------------

def rv_to_quat(rv: tuple[float, float, float]) -> tuple[float, float, float, float]:
    angle = math.sqrt(sum(c * c for c in rv))
    if angle < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(angle / 2) / angle
    return (math.cos(angle / 2), rv[0] * s, rv[1] * s, rv[2] * s)


def quat_to_rv(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    w, x, y, z = q
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2 * math.atan2(n, w)
    return (x / n * angle, y / n * angle, z / n * angle)


def quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def quat_conj(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    return (q[0], -q[1], -q[2], -q[3])


def quat_rotate(q: tuple[float, ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = quat_mul(quat_mul(q, (0.0, *v)), quat_conj(q))
    return (x, y, z)


def quat_angle(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    d = abs(sum(p * q for p, q in zip(a, b)))
    return 2 * math.acos(min(1.0, d))


def quat_slerp(a: tuple[float, ...], b: tuple[float, ...], f: float) -> tuple[float, float, float, float]:
    d = sum(p * q for p, q in zip(a, b))
    if d < 0:
        b, d = tuple(-c for c in b), -d
    if d > 0.9999995:
        out = tuple(p + f * (q - p) for p, q in zip(a, b))
    else:
        theta = math.acos(d)
        sa, sb = math.sin((1 - f) * theta) / math.sin(theta), math.sin(f * theta) / math.sin(theta)
        out = tuple(sa * p + sb * q for p, q in zip(a, b))
    n = math.sqrt(sum(c * c for c in out))
    return tuple(c / n for c in out)  # type: ignore[return-value]


def compose(pose_a: tuple[float, ...], pose_b: tuple[float, ...]) -> tuple[float, ...]:
    """pose_a ∘ pose_b for UR poses (x, y, z, rx, ry, rz)."""
    qa, qb = rv_to_quat(pose_a[3:6]), rv_to_quat(pose_b[3:6])
    t = quat_rotate(qa, pose_b[:3])
    return (pose_a[0] + t[0], pose_a[1] + t[1], pose_a[2] + t[2], *quat_to_rv(quat_mul(qa, qb)))


def inverse(pose: tuple[float, ...]) -> tuple[float, ...]:
    qi = quat_conj(rv_to_quat(pose[3:6]))
    t = quat_rotate(qi, pose[:3])
    return (-t[0], -t[1], -t[2], *quat_to_rv(qi))


# -- the kinematic twin -------------------------------------------------------------------------

class Motion:
    """A straight-line TCP move from `start` to `end` under a trapezoidal profile in path length.

    The path length is the translation (m) or, for a pure rotation, the angle (rad); v and a are
    in those units per second (what moveL's speed and acceleration mean).
    """

    def __init__(self, start: tuple[float, ...], end: tuple[float, ...], v: float, a: float,
                 t0: float) -> None:
        self.p0, self.p1 = start[:3], end[:3]
        self.q0, self.q1 = rv_to_quat(start[3:6]), rv_to_quat(end[3:6])
        length = math.dist(self.p0, self.p1)
        self.length = length if length > 1e-7 else quat_angle(self.q0, self.q1)
        self.t0 = t0
        self.v, self.a = max(v, 1e-9), max(a, 1e-9)
        self.stop_at: tuple[float, float, float, float] | None = None  # t, s, ds, decel
        if self.length * self.a < self.v * self.v:
            self.t_acc = math.sqrt(self.length / self.a)
            self.v_top = self.a * self.t_acc
            self.t_flat = 0.0
        else:
            self.t_acc = self.v / self.a
            self.v_top = self.v
            self.t_flat = (self.length - self.v * self.t_acc) / self.v

    def _planned(self, t: float) -> tuple[float, float]:
        tau = t - self.t0
        ta, tf, a, vt = self.t_acc, self.t_flat, self.a, self.v_top
        if tau <= 0:
            return 0.0, 0.0
        if tau < ta:
            return 0.5 * a * tau * tau, a * tau
        s_acc = 0.5 * a * ta * ta
        if tau < ta + tf:
            return s_acc + vt * (tau - ta), vt
        td = tau - ta - tf
        if td < ta:
            return s_acc + vt * tf + vt * td - 0.5 * a * td * td, vt - a * td
        return self.length, 0.0

    def state(self, t: float) -> tuple[float, float]:
        """Path position and speed at time t."""
        if self.stop_at is None:
            return self._planned(t)
        ts, s, ds, d = self.stop_at
        tau = min(t - ts, ds / d)
        return min(self.length, s + ds * tau - 0.5 * d * tau * tau), max(0.0, ds - d * tau)

    def stop(self, t: float, decel: float) -> None:
        s, ds = self.state(t)
        self.stop_at = (t, s, ds, max(decel, 1e-9))

    def halt(self, t: float) -> None:
        s, _ = self.state(t)
        self.stop_at = (t, s, 0.0, 1.0)

    def done(self, t: float) -> bool:
        s, ds = self.state(t)
        return ds <= 0.0 and (t > self.t0 + 2 * self.t_acc + self.t_flat or self.stop_at is not None)

    def pose(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(pose, velocity) at time t."""
        s, ds = self.state(t)
        f = s / self.length if self.length > 0 else 1.0
        p = tuple(a + f * (b - a) for a, b in zip(self.p0, self.p1))
        q = quat_slerp(self.q0, self.q1, f)
        direction = [(b - a) / self.length if self.length > 0 else 0.0 for a, b in zip(self.p0, self.p1)]
        vel = tuple(c * ds for c in direction) + (0.0, 0.0, 0.0)
        return (*p, *quat_to_rv(q)), vel


class Controller:
    """The controller's state: the twin, the safety state, the program, the registers."""

    def __init__(self, options: dict[str, Any]) -> None:
        self.lock = threading.RLock()
        self.t_start = time.monotonic()
        self.version = tuple(int(p) for p in str(options.get("version", "5.12.2.1101534")).split("."))
        while len(self.version) < 4:
            self.version += (0,)
        self.e_series = self.version[0] >= 5
        self.max_frequency = 500.0 if self.e_series else 125.0
        self.remote_control = bool(options.get("remote_control", True))
        self.run_programs = bool(options.get("run_programs", True))
        self.workspace_min = tuple(options.get("workspace_min_m", (-1.3, -1.3, -0.2)))
        self.workspace_max = tuple(options.get("workspace_max_m", (1.3, 1.3, 1.3)))
        self.floor_z = float(options.get("floor_z_m", -0.2))
        self.reach = float(options.get("reach_m", 1.3))  # UR10
        self.flange = tuple(options.get("flange_pose", (0.0, -0.6, 0.4, 0.0, math.pi, 0.0)))
        self.tcp = (0.0,) * 6
        self.payload = (0.0, (0.0, 0.0, 0.0))
        self.motion: Motion | None = None
        self.pose_now = compose(self.flange, self.tcp)
        self.vel_now = (0.0,) * 6
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.runtime_state = STOPPED
        self.control_program = False
        self.program_text = ""
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_values: dict[str, Any] = {}
        self.analog_out = [0.0, 0.0]
        self.analog_domain = [0, 0]  # 0 current, 1 voltage (RTDE guide: standard_analog_output_type)
        self.analog_in = [0.0, 0.0]
        self.digital_out = 0
        self.log: list[dict[str, Any]] = []
        self.executing = False
        self.pending: str | None = None  # what a synchronous command waits for
        self.async_count = 0
        self.async_id = 0
        self.async_running = False
        self.stalled = False
        self.triggers: list[dict[str, Any]] = []
        self.moves_started = 0
        self.unlock_after_s = float(options.get("unlock_after_s", 0.0))
        self.stopped_at = 0.0
        self.drop_requested: str | None = None  # the clock thread closes the connections

    def now(self) -> float:
        return time.monotonic() - self.t_start

    def record(self, kind: str, **fields: Any) -> None:
        self.log.append({"t": round(self.now(), 6), "kind": kind, **fields})

    # -- status words ---------------------------------------------------------------------------

    def safety_bits(self) -> int:
        bits = 0
        if self.safety_mode == NORMAL:
            bits |= 1 << BIT_NORMAL
        if self.safety_mode == PROTECTIVE_STOP:
            bits |= 1 << BIT_PROTECTIVE | 1 << BIT_STOPPED_SAFETY
        if self.safety_mode == ROBOT_EMERGENCY_STOP:
            bits |= 1 << BIT_ROBOT_ESTOP | 1 << BIT_ESTOP | 1 << BIT_STOPPED_SAFETY
        return bits

    def robot_bits(self) -> int:
        bits = 0
        if self.robot_mode >= IDLE:
            bits |= 1 << BIT_POWER_ON
        if self.runtime_state == PLAYING:
            bits |= 1 << BIT_PROGRAM_RUNNING
        return bits

    def output_value(self, name: str) -> Any:
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        simple = {
            "timestamp": self.now(), "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode, "runtime_state": self.runtime_state,
            "robot_status_bits": self.robot_bits(), "safety_status_bits": self.safety_bits(),
            "actual_TCP_pose": self.pose_now, "target_TCP_pose": self.pose_now,
            "actual_TCP_speed": self.vel_now, "target_TCP_speed": self.vel_now,
            "actual_q": HOME_Q, "target_q": HOME_Q, "tcp_offset": self.tcp,
            "standard_analog_output0": self.analog_out[0], "standard_analog_output1": self.analog_out[1],
            "standard_analog_input0": self.analog_in[0], "standard_analog_input1": self.analog_in[1],
            "actual_digital_output_bits": self.digital_out, "speed_scaling": 1.0,
            "target_speed_fraction": 1.0, "payload": self.payload[0], "payload_cog": self.payload[1],
            "analog_io_types": self.analog_domain[0] << 2 | self.analog_domain[1] << 3,
            "joint_mode": (253,) * 6, "joint_temperatures": (30.0,) * 6,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
        }
        if name in simple:
            return simple[name]
        kind = _OUTPUT_TYPES[name]
        fmt = _FMT[kind]
        count = int(fmt[:-1]) if len(fmt) > 1 else 1
        zero = 0.0 if fmt[-1] == "d" else 0
        return (zero,) * count if count > 1 else zero

    # -- the control loop (one controller cycle) ------------------------------------------------

    def step(self) -> None:
        with self.lock:
            t = self.now()
            self._advance(t)
            self._fire_triggers(t)
            if self.runtime_state == PLAYING and self.control_program:
                self._script_cycle(t)

    def _advance(self, t: float) -> None:
        m = self.motion
        if m is None:
            self.vel_now = (0.0,) * 6
            return
        pose, vel = m.pose(t)
        if self.safety_mode == NORMAL and not self._inside(pose):
            # The safety system stops the arm where it would have crossed the limit.
            m.halt(t)
            self.record("safety_limit", pose=list(self.pose_now))
            self._protective_stop("workspace limit")
            return
        self.pose_now, self.vel_now = pose, vel
        if m.done(t):
            self.motion = None
            self.vel_now = (0.0,) * 6
            self.record("at_rest", pose=list(self.pose_now))
            if self.async_running:
                self._async_finished()

    def _inside(self, pose: tuple[float, ...]) -> bool:
        return (all(lo <= c <= hi for c, lo, hi in zip(pose[:3], self.workspace_min, self.workspace_max))
                and pose[2] >= self.floor_z)

    def _fire_triggers(self, t: float) -> None:
        for trig in list(self.triggers):
            m = self.motion
            if self.moves_started < trig.get("on_move", 1) or m is None:
                continue
            s, _ = m.state(t)
            if m.length > 0 and s / m.length < trig.get("at_fraction", 0.0):
                continue
            self.triggers.remove(trig)
            self.inject(trig["fault"])

    def _write_async(self, value: int) -> None:
        # output_int_register_2: bits 24-30 operation id, 16-22 write count, 15 running, 0-14 progress
        self.async_count = (self.async_count + 1) % 128
        if value == 0:
            self.async_id = (self.async_id + 1) % 128
        reg = self.async_count << 16 | self.async_id << 24
        if value >= 0:
            reg |= 1 << 15 | min(value, 32767)
        self.out_int[2] = reg

    def _async_started(self) -> None:
        self.async_running = True
        self._write_async(0)

    def _async_finished(self) -> None:
        self.async_running = False
        self._write_async(-1)

    def _script_cycle(self, t: float) -> None:
        if self.pending is not None:
            if self.motion is None:
                self.pending = None
                self.out_int[0] = 2
            return
        cmd = int(self.in_values.get("input_int_register_0", 0))
        if cmd == 0:
            self.executing = False
            self.out_int[0] = 1
        elif not self.executing:
            self.executing = True
            if self._process(cmd, t) and self.pending is None:
                self.out_int[0] = 2

    def _d(self, i: int) -> float:
        return float(self.in_values.get(f"input_double_register_{i}", 0.0))

    def _i(self, i: int) -> int:
        return int(self.in_values.get(f"input_int_register_{i}", 0))

    def _pose_arg(self) -> tuple[float, ...]:
        return tuple(self._d(i) for i in range(6))

    def _process(self, cmd: int, t: float) -> bool:
        """Carry out one command; False if the program ended (stop script, a failed move)."""
        name = CMD_NAMES.get(cmd, f"CMD_{cmd}")
        if cmd == CMD["MOVEL"]:
            target, v, a, is_async = self._pose_arg(), self._d(6), self._d(7), self._i(1) == 1
            problems = self.unit_problems(target, v, a)
            self.record("moveL", pose=list(target), speed=v, accel=a, asynchronous=is_async,
                        tcp=list(self.tcp), problems=problems)
            if math.dist(target[:3], (0.0, 0.0, 0.0)) > self.reach:
                self.record("program_error", reason="target out of reach")
                self.runtime_state = STOPPED
                return False
            self._cancel_async()
            self.motion = Motion(self.pose_now, target, v, a, t)
            self.moves_started += 1
            if is_async:
                self._async_started()
            else:
                self.pending = "motion"
            return True
        if cmd == CMD["MOVEJ"]:
            # The twin is Cartesian: a joint move is recorded and ends at once, the TCP unmoved.
            q, v, a, is_async = self._pose_arg(), self._d(6), self._d(7), self._i(1) == 1
            self.record("moveJ", q=list(q), speed=v, accel=a, asynchronous=is_async)
            return True
        if cmd in (CMD["STOPL"], CMD["STOPJ"], CMD["SPEED_STOP"]):
            decel = self._d(0)
            is_async = cmd != CMD["SPEED_STOP"] and self._i(1) == 1
            self.record(name.lower().replace("_", ""), decel=decel, asynchronous=is_async,
                        moving=self.motion is not None)
            if self.async_running:
                self._async_finished()
            if self.motion is not None:
                self.motion.stop(t, decel)
                if not is_async:
                    self.pending = "motion"
            return True
        if cmd == CMD["SET_TCP"]:
            tcp = self._pose_arg()
            self.record("setTcp", tcp=list(tcp), problems=self.tcp_problems(tcp))
            flange = compose(self.pose_now, inverse(self.tcp))
            self.tcp = tcp
            self.pose_now = compose(flange, tcp)
            return True
        if cmd == CMD["SET_PAYLOAD"]:
            mass, cog = self._d(0), (self._d(1), self._d(2), self._d(3))
            self.record("setPayload", mass=mass, cog=list(cog))
            self.payload = (mass, cog)
            return True
        if cmd == CMD["IS_POSE_WITHIN_SAFETY_LIMITS"]:
            pose = self._pose_arg()
            ok = self._inside(pose) and math.dist(pose[:3], (0.0, 0.0, 0.0)) <= self.reach
            self.record("isPoseWithinSafetyLimits", pose=list(pose), answer=ok)
            self.out_int[1] = int(ok)
            return True
        if cmd == CMD["IS_STEADY"]:
            self.out_int[1] = int(self.motion is None)
            self.record("isSteady", answer=self.motion is None)
            return True
        if cmd == CMD["PROTECTIVE_STOP"]:
            self.record("triggerProtectiveStop")
            self._protective_stop("requested")
            return True
        if cmd == CMD["STOP_SCRIPT"]:
            self.record("stopScript")
            self.runtime_state = STOPPED
            self.control_program = False
            return False
        self.record("unsupported", command=cmd)
        return True

    def _cancel_async(self) -> None:
        if self.async_running:
            self._async_finished()

    def unit_problems(self, pose: tuple[float, ...], v: float, a: float) -> list[str]:
        problems = []
        if math.dist(pose[:3], (0.0, 0.0, 0.0)) > self.reach:
            problems.append(f"translation {math.dist(pose[:3], (0, 0, 0)):.3f} m beyond reach (mm?)")
        if math.sqrt(sum(c * c for c in pose[3:6])) > math.pi + 1e-6:
            problems.append("rotation vector longer than pi (degrees?)")
        if not 0.0 < v <= 3.0:
            problems.append(f"tool speed {v} m/s outside (0, 3]")
        if not 0.0 < a <= 150.0:
            problems.append(f"tool acceleration {a} m/s² outside (0, 150]")
        return problems

    @staticmethod
    def tcp_problems(tcp: tuple[float, ...]) -> list[str]:
        problems = []
        if math.dist(tcp[:3], (0.0, 0.0, 0.0)) > 0.5:
            problems.append("TCP offset longer than 0.5 m (mm?)")
        if math.sqrt(sum(c * c for c in tcp[3:6])) > math.pi + 1e-6:
            problems.append("TCP rotation vector longer than pi (degrees?)")
        return problems

    # -- safety and faults ----------------------------------------------------------------------

    def _halt(self) -> None:
        if self.motion is not None:
            self.motion.halt(self.now())
            self.motion = None
        self.vel_now = (0.0,) * 6
        if self.async_running:
            self._async_finished()

    def _protective_stop(self, reason: str) -> None:
        self._halt()
        self.safety_mode = PROTECTIVE_STOP
        self.stopped_at = self.now()
        if self.runtime_state == PLAYING:
            self.runtime_state = PAUSED
        self.pending = None
        self.record("protective_stop", reason=reason)

    def _end_program(self, event: str) -> None:
        """The arm halted and the control script ended (no command is carried out until replayed)."""
        self._halt()
        self.runtime_state = STOPPED
        self.control_program = False
        self.pending = None
        self.record(event)

    def inject(self, fault: str) -> None:
        with self.lock:
            if fault == "protective_stop":
                self._protective_stop("injected")
            elif fault == "emergency_stop":
                self.safety_mode = ROBOT_EMERGENCY_STOP
                self.robot_mode = POWER_OFF
                self._end_program("emergency_stop")
            elif fault == "stop_program":
                self._end_program("program_stopped")
            elif fault == "stall":
                self.stalled = True
                self.record("stall")
            elif fault == "resume_stream":
                self.stalled = False
                self.record("stream_resumed")
            elif fault in ("drop", "drop_and_refuse"):
                self.record(fault)
                self.drop_requested = fault
            else:
                raise ValueError(f"unknown fault {fault!r}")

    # -- program upload (script interfaces) -----------------------------------------------------

    def run_program(self, text: str) -> None:
        with self.lock:
            head = text.lstrip().split("\n", 1)[0]
            is_control = "rtde_control" in head
            self.record("program", name=head.strip(), control=is_control, size=len(text))
            if not (self.run_programs and self.remote_control) or self.robot_mode != RUNNING \
                    or self.safety_mode != NORMAL:
                self.record("program_refused")
                return
            self._halt()
            self.program_text = text
            self.control_program = is_control
            self.runtime_state = PLAYING
            self.executing = False
            self.pending = None
            if is_control:
                self._async_finished()
                self.out_int[0] = 1

    # -- dashboard ------------------------------------------------------------------------------

    def dashboard(self, line: str) -> str:
        with self.lock:
            cmd = line.strip()
            self.record("dashboard", command=cmd)
            v = ".".join(str(p) for p in self.version)
            modes = {POWER_OFF: "POWER_OFF", IDLE: "IDLE", RUNNING: "RUNNING"}
            safety = {NORMAL: "NORMAL", PROTECTIVE_STOP: "PROTECTIVE_STOP",
                      ROBOT_EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP"}
            states = {STOPPED: "STOPPED", PLAYING: "PLAYING", PAUSED: "PAUSED"}
            if cmd == "PolyscopeVersion":
                return f"URSoftware {v} (Dec 25 2026)"
            if cmd == "get serial number":
                return "20265500001"
            if cmd == "get robot model":
                return "UR10"
            if cmd == "is in remote control":
                return "true" if self.remote_control else "false"
            if cmd == "robotmode":
                return f"Robotmode: {modes.get(self.robot_mode, self.robot_mode)}"
            if cmd in ("safetymode", "safetystatus"):
                word = "Safetymode" if cmd == "safetymode" else "Safetystatus"
                return f"{word}: {safety.get(self.safety_mode, self.safety_mode)}"
            if cmd == "programState":
                return f"{states.get(self.runtime_state, self.runtime_state)} <unnamed>"
            if cmd == "running":
                return f"Program running: {'true' if self.runtime_state == PLAYING else 'false'}"
            if cmd == "power on":
                if self.safety_mode == ROBOT_EMERGENCY_STOP:
                    return "Failed to execute: power on"
                self.robot_mode = IDLE
                return "Powering on"
            if cmd == "power off":
                self._halt()
                self.robot_mode = POWER_OFF
                self.runtime_state = STOPPED
                return "Powering off"
            if cmd == "brake release":
                if self.robot_mode == POWER_OFF:
                    return "Failed to execute: brake release"
                self.robot_mode = RUNNING
                return "Brake releasing"
            if cmd == "unlock protective stop":
                if self.safety_mode != PROTECTIVE_STOP:
                    return "Protective stop releasing"
                if self.now() - self.stopped_at < self.unlock_after_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always "
                            "inspect cause of protective stop before unlocking")
                self.safety_mode = NORMAL
                return "Protective stop releasing"
            if cmd == "close popup":
                return "closing popup"
            if cmd == "close safety popup":
                return "closing safety popup"
            if cmd == "play":
                if self.safety_mode != NORMAL or self.robot_mode != RUNNING or not self.program_text:
                    return "Failed to execute: play"
                self.runtime_state = PLAYING
                self.control_program = "rtde_control" in self.program_text.split("\n", 1)[0]
                return "Starting program"
            if cmd == "stop":
                # "Stopped" even when nothing runs: ur_rtde stops its own script and then sends
                # "stop", and throws on any other answer.
                self._halt()
                self.runtime_state = STOPPED
                return "Stopped"
            if cmd == "pause":
                if self.runtime_state != PLAYING:
                    return "Failed to execute: pause"
                self._halt()
                self.runtime_state = PAUSED
                return "Pausing program"
            if cmd.startswith("popup "):
                return "showing popup"
            return f"could not understand: '{cmd}'"


# -- the servers ----------------------------------------------------------------------------------

class RtdeSession:
    """One RTDE client connection."""

    def __init__(self, server: Emulator, conn: socket.socket) -> None:
        self.server, self.conn, self.ctl = server, conn, server.controller
        self.output_names: list[str] = []
        self.output_fmt = ""
        self.frequency = 0.0
        self.output_ok = False
        self.inputs: dict[int, tuple[list[str], str]] = {}
        self.started = False
        self.send_lock = threading.Lock()
        self.closed = False

    def send(self, kind: int, payload: bytes) -> None:
        with self.send_lock:
            self.conn.sendall(struct.pack(">HB", 3 + len(payload), kind) + payload)

    def serve(self) -> None:
        buf = b""
        try:
            while not self.closed:
                chunk = self.conn.recv(65536)
                if not chunk:
                    break
                buf += chunk
                while len(buf) >= 3:
                    size, kind = struct.unpack(">HB", buf[:3])
                    if len(buf) < size:
                        break
                    body, buf = buf[3:size], buf[size:]
                    self.handle(kind, body)
        except OSError:
            pass
        finally:
            self.close()

    def close(self) -> None:
        self.closed = True
        self.started = False
        self.server.release_inputs(self)
        try:
            self.conn.close()
        except OSError:
            pass

    def handle(self, kind: int, body: bytes) -> None:
        ctl = self.ctl
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", body[:2])
            self.send(kind, struct.pack(">B", int(version in (1, 2))))
        elif kind == RTDE_GET_URCONTROL_VERSION:
            self.send(kind, struct.pack(">IIII", *ctl.version[:4]))
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (frequency,) = struct.unpack(">d", body[:8])
            names = [n for n in body[8:].decode().split(",") if n]
            types = [_OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            ok = 0 < frequency <= ctl.max_frequency and "NOT_FOUND" not in types
            with ctl.lock:
                ctl.record("rtde_output_setup", frequency=frequency, variables=len(names), accepted=ok)
            if ok:
                self.output_names, self.frequency, self.output_ok = names, frequency, True
                self.output_fmt = ">B" + "".join(_FMT[t] for t in types)
            self.send(kind, struct.pack(">B", 1 if ok else 0) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in body.decode().split(",") if n]
            types = []
            for n in names:
                t = _INPUT_TYPES.get(n, "NOT_FOUND")
                if t != "NOT_FOUND" and not self.server.claim_input(self, n):
                    t = "IN_USE"
                types.append(t)
            bad = any(t in ("NOT_FOUND", "IN_USE") for t in types)
            recipe = 0 if bad else len(self.inputs) + 1
            if not bad:
                self.inputs[recipe] = (names, ">" + "".join(_FMT[t] for t in types))
            self.send(kind, struct.pack(">B", recipe) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_START:
            ok = self.output_ok
            self.send(kind, struct.pack(">B", int(ok)))
            if ok:
                self.started = True
                threading.Thread(target=self.stream, daemon=True, name="ur-emu-stream").start()
        elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
            self.started = False
            self.send(kind, struct.pack(">B", 1))
        elif kind == RTDE_DATA_PACKAGE:
            recipe = body[0]
            if recipe not in self.inputs:
                return
            names, fmt = self.inputs[recipe]
            size = struct.calcsize(fmt)
            values = struct.unpack(fmt, body[1:1 + size].ljust(size, b"\0"))
            with ctl.lock:
                if ctl.stalled:
                    return
                flat = _regroup(values, fmt)
                for n, v in zip(names, flat):
                    ctl.in_values[n] = v
                self.server.apply_io(names, flat)

    def stream(self) -> None:
        period = 1.0 / self.frequency
        next_t = time.monotonic()
        while self.started and not self.closed:
            with self.ctl.lock:
                stalled = self.ctl.stalled
                values = [] if stalled else [self.ctl.output_value(n) for n in self.output_names]
            if not stalled:
                flat: list[Any] = [1]
                for v in values:
                    flat.extend(v if isinstance(v, tuple | list) else (v,))
                try:
                    self.send(RTDE_DATA_PACKAGE, struct.pack(self.output_fmt, *flat))
                except OSError:
                    return
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()


def _regroup(values: tuple[Any, ...], fmt: str) -> list[Any]:
    out: list[Any] = []
    i = 0
    j = 1  # skip ">"
    while j < len(fmt):
        if fmt[j].isdigit():
            n = int(fmt[j])
            out.append(tuple(values[i:i + n]))
            i += n
            j += 2
        else:
            out.append(values[i])
            i += 1
            j += 1
    return out


class Emulator:
    """All the listeners on one loopback address, and the controller clock."""

    def __init__(self, options: dict[str, Any]) -> None:
        self.controller = Controller(options)
        self.host, self.listeners = _bind_all(options.get("host"))
        self.sessions: list[RtdeSession] = []
        self.owners: dict[str, RtdeSession] = {}
        self.other_conns: list[socket.socket] = []
        self.stop = threading.Event()
        self.refusing = False

    def claim_input(self, session: RtdeSession, name: str) -> bool:
        owner = self.owners.get(name)
        if owner is not None and owner is not session and not owner.closed:
            return False
        self.owners[name] = session
        return True

    def release_inputs(self, session: RtdeSession) -> None:
        for n in [n for n, s in self.owners.items() if s is session]:
            del self.owners[n]

    def apply_io(self, names: list[str], values: list[Any]) -> None:
        ctl = self.controller
        got = dict(zip(names, values))
        if "standard_analog_output_mask" in got:
            mask, domain = got["standard_analog_output_mask"], got.get("standard_analog_output_type", 0)
            for i in (0, 1):
                if mask & (1 << i):
                    ctl.analog_out[i] = float(got.get(f"standard_analog_output_{i}", 0.0))
                    ctl.analog_domain[i] = (domain >> i) & 1
                    ctl.record("analog_out", output=i, value=ctl.analog_out[i],
                               domain="voltage" if ctl.analog_domain[i] else "current")
        if "standard_digital_output_mask" in got:
            mask, bits = got["standard_digital_output_mask"], got.get("standard_digital_output", 0)
            ctl.digital_out = (ctl.digital_out & ~mask) | (bits & mask)
            ctl.record("digital_out", mask=mask, bits=bits)

    def serve(self) -> None:
        for port, srv in self.listeners.items():
            threading.Thread(target=self._accept, args=(port, srv), daemon=True,
                             name=f"ur-emu-{port}").start()
        threading.Thread(target=self._clock, daemon=True, name="ur-emu-clock").start()

    def _accept(self, port: int, srv: socket.socket) -> None:
        srv.settimeout(0.1)
        while not self.stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.refusing:
                conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if port == RTDE_PORT:
                session = RtdeSession(self, conn)
                self.sessions.append(session)
                target = session.serve
            elif port == DASHBOARD_PORT:
                self.other_conns.append(conn)
                target = lambda c=conn: self._dashboard(c)  # noqa: E731
            else:
                self.other_conns.append(conn)
                target = lambda c=conn: self._script(c)  # noqa: E731
            threading.Thread(target=target, daemon=True, name=f"ur-emu-conn-{port}").start()

    def _dashboard(self, conn: socket.socket) -> None:
        try:
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buf = b""
            while True:
                chunk = conn.recv(4096)
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode("utf-8", "replace")
                    if text.strip() == "quit":
                        conn.sendall(b"Disconnected\n")
                        conn.close()
                        return
                    conn.sendall(self.controller.dashboard(text).encode() + b"\n")
        except OSError:
            return

    def _script(self, conn: socket.socket) -> None:
        buf = ""
        try:
            while True:
                chunk = conn.recv(65536)
                if not chunk:
                    return
                buf += chunk.decode("utf-8", "replace")
                # A program is "def name():" ... a line "end" at column 0 (its body is indented).
                while True:
                    begin = buf.find("def ")
                    finish = buf.find("\nend\n", begin) if begin >= 0 else -1
                    if finish < 0:
                        break
                    program, buf = buf[begin:finish + 5], buf[finish + 5:]
                    self.controller.run_program(program)
        except OSError:
            return

    def _clock(self) -> None:
        period = 1.0 / self.controller.max_frequency
        next_t = time.monotonic()
        while not self.stop.is_set():
            self.controller.step()
            drop = self.controller.drop_requested
            if drop:
                self.controller.drop_requested = None
                self.drop(refuse=drop == "drop_and_refuse")
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def drop(self, refuse: bool) -> None:
        """Close every client connection; with `refuse`, stop listening too (the controller is
        gone: new connections are refused)."""
        self.refusing = refuse
        if refuse:
            for srv in self.listeners.values():
                srv.close()
        for s in self.sessions:
            try:
                s.conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        for c in self.other_conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
                c.close()
            except OSError:
                pass
        self.other_conns.clear()

    def close(self) -> None:
        self.stop.set()
        self.drop(refuse=True)
        for srv in self.listeners.values():
            srv.close()


def _bind_all(host: str | None) -> tuple[str, dict[int, socket.socket]]:
    rng = random.Random()
    ports = (RTDE_PORT, DASHBOARD_PORT, *SCRIPT_PORTS)
    for _ in range(200):
        h = host or f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"
        bound: dict[int, socket.socket] = {}
        try:
            for p in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                bound[p] = s
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((h, p))
                s.listen(16)
        except OSError:
            for s in bound.values():
                s.close()
            if host:
                raise
            continue
        return h, bound
    raise RuntimeError("no loopback address with ports 29999, 30001-30004 free")


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--options", default="{}", help="JSON: version, workspace_min_m, ...")
    args = parser.parse_args()
    emulator = Emulator(json.loads(args.options))
    emulator.serve()
    ctl = emulator.controller
    # t0: the emulator's clock origin on this machine's monotonic clock (log times count from it)
    print(json.dumps({"host": emulator.host, "t0": ctl.t_start}), flush=True)
    for line in sys.stdin:
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "quit":
                break
            with ctl.lock:
                if op == "log":
                    reply: dict[str, Any] = {"log": ctl.log[req.get("since", 0):]}
                elif op == "state":
                    reply = {"pose": list(ctl.pose_now), "moving": ctl.motion is not None,
                             "tcp": list(ctl.tcp), "runtime_state": ctl.runtime_state,
                             "safety_mode": ctl.safety_mode, "robot_mode": ctl.robot_mode,
                             "moves_started": ctl.moves_started, "analog_out": ctl.analog_out,
                             "analog_domain": ctl.analog_domain, "payload": ctl.payload[0],
                             "sessions": sum(not s.closed for s in emulator.sessions)}
                elif op == "inject":
                    ctl.inject(req["fault"])
                    reply = {"ok": True}
                elif op == "arm":
                    ctl.triggers.append({k: v for k, v in req.items() if k != "op"})
                    reply = {"ok": True}
                elif op == "set":
                    for k, v in req.items():
                        if k != "op":
                            setattr(ctl, k, tuple(v) if isinstance(v, list) else v)
                    if "refusing" in req:
                        emulator.refusing = bool(req["refusing"])
                    reply = {"ok": True}
                else:
                    reply = {"error": f"unknown op {op!r}"}
        except Exception as e:  # noqa: BLE001 - reported to the driver
            reply = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(reply), flush=True)
    emulator.close()


# -- the driver used by the tests -----------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[2]


class UrEmulator:
    """Starts the emulator process and talks to it; a context manager that always cleans up."""

    def __init__(self, **options: Any) -> None:
        self.options = options
        self.proc: subprocess.Popen[str] | None = None
        self.host = ""
        self.t0 = 0.0

    def __enter__(self) -> UrEmulator:
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.fakes.ur_emulator", "--options", json.dumps(self.options)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=None if os.environ.get("UR_EMULATOR_DEBUG") else subprocess.DEVNULL,
            text=True, env=env, cwd=ROOT)
        try:
            hello = self._read(30.0)
            self.host, self.t0 = hello["host"], hello["t0"]
        except BaseException:
            self.__exit__()
            raise
        return self

    def _read(self, timeout_s: float) -> dict[str, Any]:
        assert self.proc is not None and self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not ready:
            raise TimeoutError("the UR emulator did not answer")
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the UR emulator ended (exit code {self.proc.wait()})")
        return json.loads(line)

    def request(self, op: str, **fields: Any) -> dict[str, Any]:
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(json.dumps({"op": op, **fields}) + "\n")
        self.proc.stdin.flush()
        reply = self._read(30.0)
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return reply

    def log(self, kind: str | None = None) -> list[dict[str, Any]]:
        entries = self.request("log")["log"]
        return [e for e in entries if kind is None or e["kind"] == kind]

    def state(self) -> dict[str, Any]:
        return self.request("state")

    def _end_program(self, event: str) -> None:
        """The arm halted and the control script ended (no command is carried out until replayed)."""
        self._halt()
        self.runtime_state = STOPPED
        self.control_program = False
        self.pending = None
        self.record(event)

    def inject(self, fault: str) -> None:
        self.request("inject", fault=fault)

    def arm(self, fault: str, *, on_move: int = 1, at_fraction: float = 0.0) -> None:
        """Inject `fault` once move number `on_move` is `at_fraction` of the way."""
        self.request("arm", fault=fault, on_move=on_move, at_fraction=at_fraction)

    def wait_for(self, predicate: Any, timeout_s: float = 30.0, what: str = "a condition") -> dict[str, Any]:
        """Poll the state until `predicate(state)`; the timeout only guards against a hang."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.state()
            if predicate(st):
                return st
            if time.monotonic() > deadline:
                raise TimeoutError(f"the UR emulator never reached {what}: {st}")
            time.sleep(0.005)

    def __exit__(self, *exc: object) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        try:
            if proc.poll() is None and proc.stdin is not None:
                proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
                proc.stdin.flush()
            proc.wait(10.0)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        for f in (proc.stdin, proc.stdout):
            if f is not None:
                f.close()


@contextmanager
def ur_emulator(**options: Any) -> Iterator[UrEmulator]:
    with UrEmulator(**options) as emu:
        yield emu


if __name__ == "__main__":
    main()
