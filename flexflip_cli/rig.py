"""Assembling a rig from a profile: the mock rig, the real one, or real devices with mock twins.

The one place that builds devices for a sweep (the CLI, the workers and the tests all come
here); the runner only drives the `Rig` it is given. Each real backend imports its hardware
library when it is built, so nothing here needs ur_rtde, pyserial or OpenCV for a mock rig.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from flexflip_cli.backends.base import Arm, Camera, Clock, Localizer, Regulators, SuccessJudge
from flexflip_cli.errors import FlexflipError, HardwareError
from flexflip_cli.stop_control import signals_held

if TYPE_CHECKING:
    from flexflip_cli.profile import Profile


@dataclass
class Rig:
    """The devices of one sweep and the clock their phases run on."""

    arm: Arm
    regulators: Regulators
    camera: Camera
    localizer: Localizer
    judge: SuccessJudge
    clock: Clock

    def make_safe(self) -> list[str]:
        """Stop the arm, then vent both regulators; each step runs even if the other fails.

        An immediate stop (second Ctrl-C, SIGTERM) is held while it runs and acted on when it
        is done, so a signal can never cut a stop or a vent short.
        """
        problems = []
        with signals_held():
            try:
                self.arm.stop()
            except Exception as exc:  # noqa: BLE001 - safing must go on whatever the arm says
                problems.append(f"arm stop failed: {exc}")
            try:
                self.regulators.vent()
            except Exception as exc:  # noqa: BLE001
                problems.append(f"venting failed: {exc}")
        return problems

    def close(self) -> None:
        self.make_safe()
        for device in (self.regulators, self.arm, self.camera):
            try:
                device.close()
            except Exception:  # noqa: BLE001 - closing is best effort once the rig is safe
                pass


def build_rig(prof: Profile, seed: int) -> Rig:
    """The mock rig when every device is a mock; the real backends otherwise."""
    if prof.is_mock:
        return build_mock_rig(prof, seed)
    return build_real_rig(prof)


def build_mock_rig(profile: Profile, seed: int, *, fault_rates: dict[str, float] | None = None) -> Rig:
    """The mock rig for a profile: its geometry, limits, timing and outcome model."""
    from flexflip_cli.backends.mock import (
        MOCK_FRAME_S, FaultInjector, MockArm, MockCamera, MockJudge, MockLocalizer, MockRegulators, VirtualClock,
    )  # fmt: skip

    timing = profile.section("timing")
    rates = dict(profile.section("faults"))
    if fault_rates:
        rates.update(fault_rates)
    faults = FaultInjector(rates, seed=seed)
    clock = VirtualClock()
    return Rig(
        arm=MockArm(clock, profile.observe_pose(), overhead_s=timing["move_overhead_s"], faults=faults, seed=seed, record_calls=False),
        regulators=MockRegulators(profile.pressures.ceiling_mpa, faults=faults, seed=seed, record_calls=False),
        # The profile's localize_s is the whole phase, the frame's grab included (as plan estimates it).
        camera=MockCamera(clock, frame_s=min(MOCK_FRAME_S, timing["localize_s"]), faults=faults),
        localizer=MockLocalizer(clock, profile.nominal_strip(), localize_s=max(0.0, timing["localize_s"] - MOCK_FRAME_S),
                                seed=seed, faults=faults),
        judge=MockJudge(outcome_model(profile), clock, seed=seed, judge_s=timing["judge_s"]),
        clock=clock,
    )


def outcome_model(profile: Profile) -> Any:
    """The mock judge's model: the calibrated surrogate, or the mechanics simulator."""
    from flexflip_cli.backends.surrogate import SurrogateOutcome

    if profile.outcome_model == "mechanics":
        from flexflip_cli.mechanics.simulator import MechanicsOutcome
        from flexflip_cli.profile import mechanics_config

        return MechanicsOutcome(mechanics_config(profile))
    return SurrogateOutcome.from_mapping(profile.section("surrogate"))


def build_real_rig(prof: Profile) -> Rig:
    """The rig a real profile names; any device that fails to come up leaves the others closed."""
    from flexflip_cli.backends.mock import RealClock
    from flexflip_cli.backends.real import build_arm, build_judge, build_regulators, vision_configs

    devices = prof.devices
    opened: list[Any] = []
    try:
        arm = build_arm(prof) if devices["arm"] != "mock" else _mock_part(prof, "arm")
        opened.append(arm)
        regs = build_regulators(prof) if devices["regulators"] != "mock" else _mock_part(prof, "regulators")
        opened.append(regs)
        camera_cfg = tag_cfg = None
        if devices["camera"] != "mock" or devices["localizer"] != "mock":
            camera_cfg, tag_cfg = vision_configs(prof)
        if devices["camera"] != "mock":
            from flexflip_cli.vision.camera import OpenCvCamera

            camera = OpenCvCamera(camera_cfg)
        else:
            camera = _mock_part(prof, "camera")
        opened.append(camera)
        if devices["localizer"] != "mock":
            from flexflip_cli.vision.localize import AprilTagLocalizer

            localizer = AprilTagLocalizer(
                tag_cfg, camera_cfg, expected_strip=prof.nominal_strip(), table_z_mm=prof.section("safety")["table_z_mm"]
            )
        else:
            localizer = _mock_part(prof, "localizer")
        judge = build_judge(prof, arm, camera, localizer) if devices["judge"] != "mock" else _mock_part(prof, "judge")
        return Rig(arm, regs, camera, localizer, judge, RealClock())
    except FlexflipError:
        _close_all(opened)
        raise
    except Exception as exc:  # a backend library failing in its own way is still a hardware error
        _close_all(opened)
        raise HardwareError(f"could not bring up the rig: {exc}") from exc
    except BaseException:  # a stop signal (Interrupted) while devices come up
        _close_all(opened)
        raise


def _mock_part(prof: Profile, kind: str) -> Any:
    """One device of the mock rig, for a profile that mocks only some of its devices."""
    return getattr(build_mock_rig(prof, 0), kind)


def _close_all(devices: list[Any]) -> None:
    for d in devices:
        try:
            if hasattr(d, "vent"):
                d.vent()
            if hasattr(d, "stop"):
                d.stop()
            d.close()
        except Exception:  # noqa: BLE001 - best effort while already failing
            pass
