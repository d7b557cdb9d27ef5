"""Mock twins of every device: they keep state, record their calls, take a seed, inject faults.

They run on a `VirtualClock`: every phase adds its duration from the profile instead of
sleeping, so a dry run reports how long the real rig would take.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexflip_cli.backends.base import ArmStatus, Judgement, StripFix, TrialContext
from flexflip_cli.errors import HardwareError, LocalizationError, SafetyStop
from flexflip_cli.geometry import Pose

FAULT_KINDS = ("serial_timeout", "serial_disconnect", "rtde_drop", "protective_stop", "dropped_frame", "tag_lost")


class VirtualClock:
    """A clock that only adds up the durations it is asked to sleep."""

    def __init__(self, start_s: float = 0.0) -> None:
        self.t_s = start_s

    def now(self) -> float:
        return self.t_s

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0.0:
            self.t_s += duration_s


class RealClock:
    """Wall time, for real devices (and mocks asked to run in real time)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


@dataclass
class FaultInjector:
    """Seeded per-call fault draws; `rates` maps a fault kind to its probability per call.

    `force` names kinds to raise at the next matching call regardless of rates (for tests).
    """

    rates: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    force: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0xFA17])
        self.active = any(v > 0 for v in self.rates.values()) or bool(self.force)

    def maybe(self, *kinds: str) -> None:
        """Raise the device error for one of `kinds` if it is due."""
        if not self.active:
            return
        for kind in kinds:
            if kind in self.force:
                self.force.remove(kind)
                raise _fault(kind)
            rate = self.rates.get(kind, 0.0)
            if rate > 0 and self._rng.random() < rate:
                raise _fault(kind)


def _fault(kind: str) -> HardwareError:
    messages = {
        "serial_timeout": HardwareError("regulator bridge: no reply within 0.5 s (serial timeout)"),
        "serial_disconnect": HardwareError("regulator bridge: serial port disconnected"),
        "rtde_drop": HardwareError("arm: RTDE connection dropped"),
        "protective_stop": SafetyStop("arm: protective stop"),
        "dropped_frame": HardwareError("camera: frame dropped"),
        "tag_lost": LocalizationError("localizer: tag not found in the frame"),
    }
    return messages[kind]


class MockArm:
    """A UR arm that moves instantly in state and `move_time` on the clock."""

    def __init__(
        self,
        clock: VirtualClock,
        start: Pose,
        *,
        overhead_s: float = 0.3,
        faults: FaultInjector | None = None,
        seed: int = 0,
        record_calls: bool = True,
    ) -> None:
        self.clock = clock
        self.pose = start
        self.overhead_s = overhead_s
        self.faults = faults or FaultInjector()
        self.calls: list[tuple[str, Any]] = []
        self.protective_stopped = False
        self.moving = False
        self.travel_mm = 0.0
        self._record = record_calls

    def _log(self, name: str, arg: Any = None) -> None:
        if self._record:
            self.calls.append((name, arg))

    def move_to(self, pose: Pose, *, speed_mm_s: float, accel_mm_s2: float) -> None:
        if self._record:
            self.calls.append(("move_to", pose))
        if self.protective_stopped:
            raise SafetyStop("arm: protective stop is active; clear it on the pendant")
        self.moving = True
        if self.faults.active:
            try:
                self.faults.maybe("rtde_drop", "protective_stop")
            except SafetyStop:
                self.protective_stopped = True
                raise
        distance = math.dist(self.pose.t_mm, pose.t_mm)
        # Trapezoidal profile: accelerate, cruise, decelerate.
        t_acc = speed_mm_s / accel_mm_s2
        if distance < speed_mm_s * t_acc:
            duration = 2.0 * (distance / accel_mm_s2) ** 0.5
        else:
            duration = distance / speed_mm_s + t_acc
        self.clock.sleep(duration + self.overhead_s)
        self.travel_mm += distance
        self.pose = pose
        self.moving = False

    def stop(self) -> None:
        self._log("stop")
        self.moving = False

    def read_pose(self) -> Pose:
        return self.pose

    def is_pose_safe(self, pose: Pose) -> bool:
        return True

    def status(self) -> ArmStatus:
        return ArmStatus(
            connected=True,
            protective_stopped=self.protective_stopped,
            safety_mode="PROTECTIVE_STOP" if self.protective_stopped else "NORMAL",
        )

    def close(self) -> None:
        self._log("close")


class MockRegulators:
    """Two channels that remember their setpoint and read it back with a little noise."""

    def __init__(
        self,
        ceiling_mpa: float,
        *,
        faults: FaultInjector | None = None,
        seed: int = 0,
        noise_mpa: float = 0.001,
        record_calls: bool = True,
    ) -> None:
        self.ceiling_mpa = ceiling_mpa
        self.faults = faults or FaultInjector()
        self.pressure_mpa = {1: 0.0, 2: 0.0}
        self.calls: list[tuple[str, Any]] = []
        self.noise_mpa = noise_mpa
        self._rng = np.random.default_rng([seed, 0x9E6])
        self._record = record_calls

    def set_pressure(self, channel: int, p_mpa: float) -> None:
        if self._record:
            self.calls.append(("set_pressure", (channel, p_mpa)))
        if channel not in (1, 2):
            raise ValueError(f"channel must be 1 or 2, got {channel}")
        if not 0.0 <= p_mpa <= self.ceiling_mpa:
            raise SafetyStop(f"regulators: {p_mpa:g} MPa is outside 0..{self.ceiling_mpa:g} MPa")
        if self.faults.active:
            self.faults.maybe("serial_timeout", "serial_disconnect")
        self.pressure_mpa[channel] = p_mpa

    def read_pressure(self, channel: int) -> float | None:
        p = self.pressure_mpa[channel]
        return round(max(0.0, p + float(self._rng.normal(0.0, self.noise_mpa))), 4) if p else 0.0

    def vent(self) -> None:
        if self._record:
            self.calls.append(("vent", None))
        # Venting is the safe state: it never fails in the mock, even while faults are injected.
        self.pressure_mpa = {1: 0.0, 2: 0.0}

    @property
    def vented(self) -> bool:
        return self.pressure_mpa[1] == 0.0 and self.pressure_mpa[2] == 0.0

    def close(self) -> None:
        self.vent()


class MockCamera:
    """A camera whose frames are a tiny blank image; it only costs time and may drop frames."""

    def __init__(self, clock: VirtualClock, *, frame_s: float = 0.05, faults: FaultInjector | None = None) -> None:
        self.clock = clock
        self.frame_s = frame_s
        self.faults = faults or FaultInjector()
        self.frames = 0
        self._frame = np.zeros((4, 4), np.uint8)

    def grab(self) -> np.ndarray:
        self.clock.sleep(self.frame_s)
        if self.faults.active:
            self.faults.maybe("dropped_frame")
        self.frames += 1
        return self._frame

    def close(self) -> None:
        pass


class MockLocalizer:
    """Finds the strip at its nominal pose, jittered by a seeded millimetre-level noise."""

    def __init__(
        self,
        clock: VirtualClock,
        nominal: Pose,
        *,
        localize_s: float = 0.5,
        noise_mm: float = 0.2,
        seed: int = 0,
        faults: FaultInjector | None = None,
    ) -> None:
        self.clock = clock
        self.nominal = nominal
        self.localize_s = localize_s
        self.noise_mm = noise_mm
        self.faults = faults or FaultInjector()
        self._rng = np.random.default_rng([seed, 0x10C])

    def locate(self, frame: np.ndarray, base_tcp: Pose) -> StripFix:
        self.clock.sleep(self.localize_s)
        if self.faults.active:
            self.faults.maybe("tag_lost")
        dx, dy = self._rng.normal(0.0, self.noise_mm, 2).tolist() if self.noise_mm else (0.0, 0.0)
        pose = self.nominal.offset(dx, dy, 0.0)
        return StripFix(pose, {"tag_id": 0, "offset_mm": round(math.hypot(dx, dy), 3)})


class MockJudge:
    """Draws each trial's outcome from an outcome model with a per-trial seed.

    The seed is (run seed, trial index), so a resumed run, or one whose trials were retried after
    faults, decides every trial exactly as an uninterrupted, fault-free one would.
    """

    def __init__(self, model: Any, clock: VirtualClock, *, seed: int = 0, judge_s: float = 1.0) -> None:
        self.model = model
        self.clock = clock
        self.seed = seed
        self.judge_s = judge_s

    def judge(self, ctx: TrialContext) -> Judgement:
        self.clock.sleep(self.judge_s)
        rng = trial_rng(self.seed, ctx.trial_index)
        # A model with wear (the surrogate's drift knobs) is asked as it is at this trial.
        model = self.model.at_trial(ctx.trial_index) if hasattr(self.model, "at_trial") else self.model
        return model.decide(ctx.x_mm, ctx.z_mm, ctx.theta_deg, rng)


_UINT32_END = 1 << 32


def trial_rng(seed: int, trial_index: int) -> np.random.Generator:
    """`np.random.default_rng([seed, trial_index])`, the same stream at half the cost.

    numpy seeds a SeedSequence from a list of ints by cutting each into 32-bit words; below
    2**32 each int is one word, and the SeedSequence of those words as a uint32 array is the
    same one, without the conversion that is most of the cost of a mock trial's seeding.
    """
    if 0 <= seed < _UINT32_END and 0 <= trial_index < _UINT32_END:
        entropy: Any = np.array((seed, trial_index), np.uint32)
    else:
        entropy = [seed, trial_index]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))
