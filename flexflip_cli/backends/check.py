"""`flexflip check`: connect each device in turn and report what it found. Moves nothing.

The arm is checked through RTDE receive only: constructing the control interface would upload
a script and take the robot over, which a check must not do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from flexflip_cli.backends.hw_config import ArmConfig, RegulatorConfig, SafetyConfig
from flexflip_cli.backends.serial_regulators import SerialFactory, SerialRegulators
from flexflip_cli.backends.ur import (
    RTDE_PORT,
    ROBOT_MODES,
    SAFETY_MODES,
    check_pose_limits,
    construct_with_watchdog,
    disconnect_quietly,
    probe_rtde,
    rehearse_connect,
    remote_control_problem,
)
from flexflip_cli.backends.ur_analog import UrAnalogRegulators
from flexflip_cli.errors import FlexflipError
from flexflip_cli.geometry import Pose


@dataclass(frozen=True)
class CheckReport:
    """One device's check: whether it is usable, and one line per finding or failure."""

    device: str
    ok: bool
    lines: tuple[str, ...]

    def render(self) -> str:
        mark = "ok" if self.ok else "FAILED"
        return "\n".join(f"{self.device}: {mark}: {line}" for line in self.lines)


def _real_receive(host: str, frequency: float) -> Any:
    import rtde_receive

    return rtde_receive.RTDEReceiveInterface(host, frequency)


def check_arm(
    config: ArmConfig,
    safety: SafetyConfig | None = None,
    *,
    receive_factory: Callable[[str, float], Any] | None = None,
    probe: Callable[[str, float], None] | None = None,
    remote_check: Callable[[str, float], str | None] | None = None,
) -> CheckReport:
    """Connect to the UR's RTDE receive interface and report robot mode, safety mode, TCP;
    ask its dashboard server whether a program can be sent (remote control)."""
    host, timeout_s = config.host, config.connect_timeout_s
    if probe is None and receive_factory is None:
        probe = probe_rtde
    if remote_check is None and receive_factory is None:
        remote_check = remote_control_problem
    make = receive_factory or _real_receive
    frequency = config.rtde_frequency_hz if config.rtde_frequency_hz is not None else -1.0
    try:
        if probe is not None:
            probe(host, timeout_s)
        if receive_factory is None:
            rehearse_connect("receive", host, frequency, timeout_s)
        rx = construct_with_watchdog(lambda: make(host, frequency), timeout_s,
                                     f"RTDE receive at {host}:{RTDE_PORT}", disconnect_quietly)
    except FlexflipError as e:
        return CheckReport("arm", False, (str(e),))
    try:
        robot = int(rx.getRobotMode())
        mode = int(rx.getSafetyMode())
        protective = bool(rx.isProtectiveStopped())
        emergency = bool(rx.isEmergencyStopped())
        tcp = Pose.from_ur(rx.getActualTCPPose())
    except RuntimeError as e:
        return CheckReport("arm", False, (f"connected to {host} but reading failed: {e}",))
    finally:
        disconnect_quietly(rx)
    x, y, z = tcp.t_mm
    lines = [
        f"connected to {host}:{RTDE_PORT}",
        f"robot mode {ROBOT_MODES.get(robot, robot)}",
        f"safety mode {SAFETY_MODES.get(mode, mode)}",
        f"TCP at ({x:.1f}, {y:.1f}, {z:.1f}) mm",
    ]
    ok = True
    if emergency or protective:
        ok = False
        kind = "emergency" if emergency else "protective"
        lines.append(f"{kind} stop: clear it on the pendant")
    elif robot != 7:  # RUNNING: powered on, brakes released; no program runs otherwise
        ok = False
        lines.append(f"the arm is not running (robot mode {ROBOT_MODES.get(robot, robot)}): power it on "
                     "and release the brakes, or ur_rtde's control program cannot run")
    if remote_check is not None:
        try:
            problem = remote_check(host, timeout_s)
        except FlexflipError as e:
            ok, problem = False, str(e)
        if problem is not None:
            ok = False
            lines.append(problem)
    if safety is not None:
        problems = check_pose_limits(tcp, safety)
        lines.append("TCP inside the profile's limits" if not problems
                     else "TCP outside the profile's limits: " + "; ".join(problems))
    return CheckReport("arm", ok, tuple(lines))


def check_regulators(
    config: RegulatorConfig,
    *,
    serial_factory: SerialFactory | None = None,
    io_factory: Callable[[str], Any] | None = None,
    receive_factory: Callable[[str], Any] | None = None,
    connect_timeout_s: float = 2.0,
) -> CheckReport:
    """Open the regulators (which vents them), report id and readback of both channels, close."""
    if config.backend == "mock":
        return CheckReport("regulators", True, ("mock backend: nothing to connect",))
    regs: SerialRegulators | UrAnalogRegulators | None = None
    lines: list[str] = []
    try:
        if config.backend == "serial":
            assert config.serial is not None
            regs = SerialRegulators(config, serial_factory=serial_factory)
            lines.append(f"serial bridge on {config.serial.port}: {regs.identify()}")
        else:
            assert config.ur_analog is not None
            regs = UrAnalogRegulators(config, io_factory, receive_factory=receive_factory,
                                      connect_timeout_s=connect_timeout_s)
            lines.append(f"UR analog outputs {config.ur_analog.outputs} on "
                         f"{config.ur_analog.host}, signal {config.ur_analog.signal}")
        for ch in (1, 2):
            p = regs.read_pressure(ch)
            lines.append(f"channel {ch} readback " + ("none (no monitor input)" if p is None
                                                      else f"{p:.3f} MPa after vent"))
        lines.append(f"limit {config.limit_mpa:g} MPa")
        return CheckReport("regulators", True, tuple(lines))
    except FlexflipError as e:
        return CheckReport("regulators", False, (*lines, str(e)))
    finally:
        if regs is not None:
            regs.close()
