"""One small protocol per device kind. Everything outside `backends/` speaks these.

Units: poses are `geometry.Pose` in mm / rotation vectors; pressures in MPa; times in s.
Devices raise `HardwareError` (recoverable: the trial becomes a `fault`) or `SafetyStop`
(the sweep stops with the rig safe).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from flexflip_cli.geometry import Pose


class Clock(Protocol):
    """Where phase durations go: the real clock sleeps, the virtual one only adds them up."""

    def now(self) -> float: ...
    def sleep(self, duration_s: float) -> None: ...


@dataclass(frozen=True)
class ArmStatus:
    """What the arm reports about its safety state."""

    connected: bool
    protective_stopped: bool = False
    emergency_stopped: bool = False
    safety_mode: str = "NORMAL"
    robot_mode: str = "RUNNING"


class Arm(Protocol):
    def move_to(self, pose: Pose, *, speed_mm_s: float, accel_mm_s2: float) -> None:
        """Linear move of the TCP to `pose` (base frame); blocks until it arrives."""

    def stop(self) -> None:
        """Stop any motion now."""

    def read_pose(self) -> Pose:
        """The actual TCP pose in the base frame."""

    def is_pose_safe(self, pose: Pose) -> bool:
        """The robot's own safety limits (UR: isPoseWithinSafetyLimits)."""

    def status(self) -> ArmStatus: ...

    def close(self) -> None: ...


class Regulators(Protocol):
    """Two pressure channels: 1 = finger #1 (fix), 2 = finger #2 (flex)."""

    def set_pressure(self, channel: int, p_mpa: float) -> None: ...
    def read_pressure(self, channel: int) -> float | None: ...
    def vent(self) -> None: ...
    def close(self) -> None: ...


class Camera(Protocol):
    def grab(self) -> np.ndarray:
        """One frame (uint8, H×W or H×W×3 BGR), undistorted if the camera has intrinsics."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class StripFix:
    """Where the strip is: T_base_S, with what the localizer measured to get it."""

    base_strip: Pose
    evidence: dict[str, Any] = field(default_factory=dict)


class Localizer(Protocol):
    def locate(self, frame: np.ndarray, base_tcp: Pose) -> StripFix:
        """T_base_S from one frame taken with the TCP at `base_tcp`; LocalizationError if not."""


@dataclass(frozen=True)
class TrialContext:
    """What a judge may need to know about the trial it judges."""

    trial_index: int
    x_mm: float
    z_mm: float
    theta_deg: float
    target: Pose
    strip: StripFix


@dataclass(frozen=True)
class Judgement:
    """A judge's verdict: `success` or `failure` (with a failure mode), and its evidence."""

    outcome: str
    failure_mode: str | None = None
    evidence: dict[str, Any] = field(default_factory=dict)


class SuccessJudge(Protocol):
    def judge(self, ctx: TrialContext) -> Judgement: ...
