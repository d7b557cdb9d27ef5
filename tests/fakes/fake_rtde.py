"""A fake UR controller behind fake ur_rtde interfaces that record every call.

Only methods that exist on the installed `rtde_control.RTDEControlInterface`,
`rtde_receive.RTDEReceiveInterface` and `rtde_io.RTDEIOInterface` are offered, with the same
parameter names (tests/test_ur_fakes_match_real.py checks this), so the fakes cannot drift.
State and fault switches live on `FakeUr`, shared by the three interfaces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

# UR safety-mode and robot-mode numbers as RTDE reports them.
SAFETY_NORMAL = 1
SAFETY_PROTECTIVE_STOP = 3
SAFETY_ROBOT_EMERGENCY_STOP = 7
ROBOT_RUNNING = 7


@dataclass
class FakeUr:
    """The controller's state, a call log shared by every interface, and fault switches."""

    host: str = "192.168.1.10"
    tcp_pose: list[float] = field(default_factory=lambda: [0.3, -0.4, 0.3, 3.1416, 0.0, 0.0])
    tcp_offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    protective_stopped: bool = False
    emergency_stopped: bool = False
    digital_in: dict[int, bool] = field(default_factory=dict)
    analog_in: list[float] = field(default_factory=lambda: [0.0, 0.0])
    analog_out: dict[int, tuple[str, float]] = field(default_factory=dict)
    calls: list[tuple[str, tuple[Any, ...]]] = field(default_factory=list)
    # Fault switches.
    unsafe_poses: bool = False  # isPoseWithinSafetyLimits says no
    protective_stop_on_move: bool = False  # the next moveL ends in a protective stop
    move_raises: bool = False  # the RTDE link drops during moveL
    io_returns: bool = True
    io_raises: bool = False  # the IO interface's link is gone: its writes raise
    program_running: bool = True  # the control script runs (isProgramRunning)
    # An asynchronous moveL takes this long (s) on the wall clock; 0 arrives at once.
    move_time_s: float = 0.0
    stall_moves: bool = False  # an asynchronous move starts, then never progresses
    motion: tuple[list[float], list[float], float, float] | None = None  # start, target, t0, duration

    def pose_now(self) -> list[float]:
        """The TCP pose, interpolated along a running asynchronous move (ends the move on arrival)."""
        if self.motion is None:
            return list(self.tcp_pose)
        start, target, t0, duration = self.motion
        f = 0.0 if self.stall_moves else min(1.0, (time.monotonic() - t0) / duration) if duration > 0 else 1.0
        pose = [a + f * (b - a) for a, b in zip(start, target)]
        if f >= 1.0:
            self.motion = None
        self.tcp_pose = pose
        return list(pose)

    def control(self, hostname: str, frequency: float = -1.0) -> FakeRtdeControl:
        self.calls.append(("RTDEControlInterface", (hostname, frequency)))
        return FakeRtdeControl(self)

    def receive(self, hostname: str, frequency: float = -1.0) -> FakeRtdeReceive:
        self.calls.append(("RTDEReceiveInterface", (hostname, frequency)))
        return FakeRtdeReceive(self)

    def io(self, hostname: str) -> FakeRtdeIO:
        self.calls.append(("RTDEIOInterface", (hostname,)))
        return FakeRtdeIO(self)

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]


class FakeRtdeControl:
    def __init__(self, ur: FakeUr) -> None:
        self._ur = ur
        self._connected = True

    def _log(self, name: str, *args: Any) -> None:
        self._ur.calls.append((name, args))

    def moveL(self, pose: list[float], speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        self._log("moveL", list(pose), speed, acceleration, asynchronous)
        ur = self._ur
        if ur.move_raises:
            self._connected = False
            raise RuntimeError("RTDEControlInterface: failed to send command")
        if ur.protective_stopped:
            return False
        if ur.protective_stop_on_move:
            # Accepted, then the arm hits something at once.
            ur.protective_stopped = True
            return True
        if asynchronous:
            ur.motion = (ur.pose_now(), list(pose), time.monotonic(), ur.move_time_s)
            return True
        ur.tcp_pose = list(pose)
        return True

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:
        self._log("stopL", a, asynchronous)
        self._ur.pose_now()
        self._ur.motion = None

    def isSteady(self) -> bool:
        self._ur.pose_now()
        return self._ur.motion is None

    def getAsyncOperationProgressEx(self) -> FakeAsyncStatus:
        self._ur.pose_now()
        return FakeAsyncStatus(self._ur.motion is not None)

    def setTcp(self, arg0: list[float]) -> bool:
        self._log("setTcp", list(arg0))
        self._ur.tcp_offset = list(arg0)
        return True

    def setPayload(self, arg0: float, arg1: list[float]) -> bool:
        self._log("setPayload", float(arg0), list(arg1))
        return True

    def isPoseWithinSafetyLimits(self, arg0: list[float]) -> bool:
        self._log("isPoseWithinSafetyLimits", list(arg0))
        return not self._ur.unsafe_poses

    def isProgramRunning(self) -> bool:
        return self._connected and self._ur.program_running

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._log("control.disconnect")
        self._connected = False


class FakeAsyncStatus:
    """What getAsyncOperationProgressEx returns (rtde_control.AsyncOperationStatus)."""

    def __init__(self, running: bool) -> None:
        self._running = running

    def isAsyncOperationRunning(self) -> bool:
        return self._running


class FakeRtdeReceive:
    def __init__(self, ur: FakeUr) -> None:
        self._ur = ur
        self._connected = True

    def getActualTCPPose(self) -> list[float]:
        return self._ur.pose_now()

    def getTimestamp(self) -> float:
        # the controller's clock: each read a new data package
        self._stamps = getattr(self, "_stamps", 0) + 1
        return self._stamps * 0.002

    def isProtectiveStopped(self) -> bool:
        return self._ur.protective_stopped

    def isEmergencyStopped(self) -> bool:
        return self._ur.emergency_stopped

    def getSafetyMode(self) -> int:
        if self._ur.emergency_stopped:
            return SAFETY_ROBOT_EMERGENCY_STOP
        return SAFETY_PROTECTIVE_STOP if self._ur.protective_stopped else SAFETY_NORMAL

    def getRobotMode(self) -> int:
        return ROBOT_RUNNING

    def getDigitalInState(self, arg0: int) -> bool:
        self._ur.calls.append(("getDigitalInState", (arg0,)))
        return self._ur.digital_in.get(arg0, False)

    def getStandardAnalogInput0(self) -> float:
        return self._ur.analog_in[0]

    def getStandardAnalogInput1(self) -> float:
        return self._ur.analog_in[1]

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._ur.calls.append(("receive.disconnect", ()))
        self._connected = False


class FakeRtdeIO:
    def __init__(self, ur: FakeUr) -> None:
        self._ur = ur
        self._connected = True

    def setAnalogOutputVoltage(self, arg0: int, arg1: float) -> bool:
        self._ur.calls.append(("setAnalogOutputVoltage", (arg0, arg1)))
        if self._ur.io_raises:
            raise RuntimeError("write: Broken pipe")
        self._ur.analog_out[arg0] = ("voltage", arg1)
        return self._ur.io_returns

    def setAnalogOutputCurrent(self, arg0: int, arg1: float) -> bool:
        self._ur.calls.append(("setAnalogOutputCurrent", (arg0, arg1)))
        if self._ur.io_raises:
            raise RuntimeError("write: Broken pipe")
        self._ur.analog_out[arg0] = ("current", arg1)
        return self._ur.io_returns

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._ur.calls.append(("io.disconnect", ()))
        self._connected = False
