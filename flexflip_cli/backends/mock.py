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


class StandardNormals:
    """A generator's standard normal draws one at a time, taken from it a block at a time: the
    same numbers in the same order as one `standard_normal()` (or `normal()`) call per draw,
    since numpy fills a block draw by draw, without numpy's per-call cost on every draw."""

    __slots__ = ("_rng", "_block", "_next")

    def __init__(self, rng: np.random.Generator, block: int = 256) -> None:
        self._rng = rng
        self._block = block
        self._next = iter(())

    def draw(self) -> float:
        for z in self._next:
            return z
        self._next = iter(self._rng.standard_normal(self._block).tolist())
        return next(self._next)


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
        self._normals = StandardNormals(np.random.default_rng([seed, 0x9E6]))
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
        # rng.normal(0, noise) is 0.0 + noise · z (numpy's own arithmetic); float(f"{v:.4f}") is
        # round(v, 4) without its printf.
        return float(f"{max(0.0, p + (0.0 + self.noise_mpa * self._normals.draw())):.4f}") if p else 0.0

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


MOCK_FRAME_S = 0.05  # a frame's grab on the mock camera (s)


class MockCamera:
    """A camera whose frames are a tiny blank image; it only costs time and may drop frames."""

    def __init__(self, clock: VirtualClock, *, frame_s: float = MOCK_FRAME_S, faults: FaultInjector | None = None) -> None:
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
        self._normals = StandardNormals(np.random.default_rng([seed, 0x10C]))

    def locate(self, frame: np.ndarray, base_tcp: Pose) -> StripFix:
        self.clock.sleep(self.localize_s)
        if self.faults.active:
            self.faults.maybe("tag_lost")
        if self.noise_mm:
            normals, noise_mm = self._normals, self.noise_mm
            dx, dy = 0.0 + noise_mm * normals.draw(), 0.0 + noise_mm * normals.draw()
        else:
            dx, dy = 0.0, 0.0
        pose = self.nominal.offset(dx, dy, 0.0)
        return StripFix(pose, {"tag_id": 0, "offset_mm": float(f"{math.hypot(dx, dy):.3f}")})  # round(·, 3)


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
        self._streams = TrialStreams(seed)

    def judge(self, ctx: TrialContext) -> Judgement:
        self.clock.sleep(self.judge_s)
        if self._streams.seed != self.seed:  # the seed was changed after construction
            self._streams = TrialStreams(self.seed)
        rng = self._streams.rng(ctx.trial_index)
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


# numpy's SeedSequence (O'Neill's seed_seq_fe hash, pool of four 32-bit words) and PCG64's seeding
# step, for `TrialStreams`; test_store_runner checks every stream against numpy's own.
_M32 = 0xFFFFFFFF
_M128 = (1 << 128) - 1
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R = 0xCA01F9DD, 0x4973F715
_PCG64_MULT = (2549297995355413924 << 64) + 4865540595714422341


def pcg64_states(seed: int, first: int, n: int) -> list[tuple[int, int]]:
    """PCG64's (state, inc) as seeded by `SeedSequence([seed, i])`, for i in first .. first + n − 1.

    The hash is computed over all n trials at once in uint32 arithmetic (wrapping is the hash's
    own modulo 2**32); seed and every i must be below 2**32 (one entropy word each).
    """
    u32 = np.uint32
    words = [np.full(n, seed, u32), np.arange(first, first + n, dtype=np.uint64).astype(u32),
             np.zeros(n, u32), np.zeros(n, u32)]  # fmt: skip
    hash_const = _INIT_A

    def hashmix(value: np.ndarray) -> np.ndarray:
        nonlocal hash_const
        value = value ^ u32(hash_const)
        hash_const = (hash_const * _MULT_A) & _M32
        value = value * u32(hash_const)
        return value ^ (value >> u32(16))

    pool = [hashmix(w) for w in words]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                mixed = u32(_MIX_MULT_L) * pool[dst] - u32(_MIX_MULT_R) * hashmix(pool[src])
                pool[dst] = mixed ^ (mixed >> u32(16))
    # generate_state(4, uint64): eight words from the pool in turn, paired little-endian.
    hash_const = _INIT_B
    out = []
    for k in range(8):
        value = pool[k % 4] ^ u32(hash_const)
        hash_const = (hash_const * _MULT_B) & _M32
        value = value * u32(hash_const)
        out.append((value ^ (value >> u32(16))).astype(np.uint64))
    seed_hi, seed_lo, inc_hi, inc_lo = (out[2 * k] | (out[2 * k + 1] << np.uint64(32)) for k in range(4))
    states = []
    for s_hi, s_lo, i_hi, i_lo in zip(seed_hi.tolist(), seed_lo.tolist(), inc_hi.tolist(), inc_lo.tolist()):
        # pcg_setseq_128_srandom_r: state 0, one step, add the seed, one more step.
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _M128
        state = ((((inc + ((s_hi << 64) | s_lo)) & _M128) * _PCG64_MULT) + inc) & _M128
        states.append((state, inc))
    return states


class TrialStreams:
    """The generator of each trial, `np.random.default_rng([seed, trial_index])`, at a tenth of
    the cost: one PCG64 whose state is set per trial, the states hashed for a block of trial
    indices at a time (a sweep asks for its trial indices in order).

    `rng(i)` returns the same Generator object each time: draw from it before the next call.
    """

    BLOCK = 1024

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self._bits = np.random.PCG64(0)
        self._generator = np.random.Generator(self._bits)
        self._first = -1
        self._states: list[tuple[int, int]] = []
        # The state as PCG64 takes it; the inner dict is refilled per trial (the setter copies).
        self._inner = {"state": 0, "inc": 0}
        self._state = {"bit_generator": "PCG64", "state": self._inner, "has_uint32": 0, "uinteger": 0}

    def rng(self, trial_index: int) -> np.random.Generator:
        if not (0 <= self.seed < _UINT32_END and 0 <= trial_index < _UINT32_END):
            return trial_rng(self.seed, trial_index)
        k = trial_index - self._first
        if not 0 <= k < len(self._states):
            self._first = trial_index - trial_index % self.BLOCK
            self._states = pcg64_states(self.seed, self._first, min(self.BLOCK, _UINT32_END - self._first))
            k = trial_index - self._first
        inner = self._inner
        inner["state"], inner["inc"] = self._states[k]
        self._bits.state = self._state
        return self._generator
