"""`flexflip check`: connect each device of a profile in turn and say what was found."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flexflip_cli.backends.check import CheckReport, check_arm, check_regulators
from flexflip_cli.errors import FlexflipError
from flexflip_cli.profile import Profile

# Builds the UR arm from its config and the safety limits (tests pass one over a fake controller).
ArmConnector = Callable[[Any, Any], Any]


def check_profile(prof: Profile, *, move: bool = False, connect_arm: ArmConnector | None = None) -> list[CheckReport]:
    """One report per device; nothing moves unless `move` is given (`connect_arm` builds the arm)."""
    from flexflip_cli.backends.real import arm_config, regulator_config, safety_config

    devices = prof.devices
    reports: list[CheckReport] = []
    if devices["arm"] == "mock":
        reports.append(CheckReport("arm", True, ("mock backend: nothing to connect",)))
    else:
        report = check_arm(arm_config(prof), safety_config(prof))
        if report.ok and move:
            report = move_check(prof, report, connect_arm)
        reports.append(report)
    timeout_s = prof.section("arm")["connect_timeout_s"]
    reports.append(check_regulators(regulator_config(prof), connect_timeout_s=timeout_s))
    reports += _vision_reports(prof)
    reports.append(_judge_report(prof))
    return reports


_JUDGES = {
    "mock": "the {model} outcome model decides (no device)",
    "vision": "lifts the hand {lift_mm:g} mm and sees whether the tag rose with it (needs the camera and the tag)",
    "operator": "asks the operator at the terminal after each trial (a sweep without a terminal is refused)",
    "digital_input": "reads a switch on the UR's digital inputs",
}


def _judge_report(prof: Profile) -> CheckReport:
    """What decides success: the judge the profile names, and what it needs (nothing to connect
    of its own: it works through the devices above)."""
    kind = prof.devices["judge"]
    text = _JUDGES.get(kind, kind).format(model=prof.outcome_model, lift_mm=prof.section("arm")["lift_mm"])
    return CheckReport("judge", True, (f"{kind}: {text}",))


def _vision_reports(prof: Profile) -> list[CheckReport]:
    """The camera (a frame grabbed), then the localizer (the strip's tag found in that frame)."""
    from flexflip_cli.backends.real import vision_configs

    devices = prof.devices
    reports: list[CheckReport] = []
    if devices["camera"] == "mock":
        reports.append(CheckReport("camera", True, ("mock backend: nothing to connect",)))
        if devices["localizer"] == "mock":
            reports.append(CheckReport("localizer", True, ("mock backend: nothing to connect",)))
        else:
            reports.append(CheckReport("localizer", True, ("apriltag: not tried (no real camera to see the tag)",)))
        return reports
    frame = None
    try:
        from flexflip_cli.vision.camera import OpenCvCamera

        camera_cfg, tag_cfg = vision_configs(prof)
        cam = OpenCvCamera(camera_cfg)
        try:
            frame = cam.grab()
        finally:
            cam.close()
        reports.append(CheckReport("camera", True, (f"frame {frame.shape[1]}×{frame.shape[0]}",)))
    except FlexflipError as exc:
        reports.append(CheckReport("camera", False, (str(exc),)))
        return reports
    if devices["localizer"] == "mock":
        reports.append(CheckReport("localizer", True, ("mock backend: nothing to connect",)))
        return reports
    try:
        from flexflip_cli.vision.localize import detect_tag_pose, to_gray

        pose = detect_tag_pose(to_gray(frame), tag_cfg, camera_cfg)
        reports.append(CheckReport("localizer", True, (f"tag {pose.tag_id} seen at {pose.distance_mm:.0f} mm",)))
    except FlexflipError as exc:
        reports.append(CheckReport("localizer", False, (str(exc),)))
    return reports


def move_check(prof: Profile, report: CheckReport, connect_arm: ArmConnector | None = None) -> CheckReport:
    """Move to the observe pose and back to where the arm was, with every limit checked."""
    from flexflip_cli.backends.real import arm_config, safety_config
    from flexflip_cli.backends.ur import UrArm

    a = prof.section("arm")
    try:
        arm = (connect_arm or UrArm)(arm_config(prof), safety_config(prof))
        try:
            start = arm.read_pose()
            arm.move_to(prof.observe_pose(), speed_mm_s=a["approach_speed_mm_s"], accel_mm_s2=a["accel_mm_s2"])
            arm.move_to(start, speed_mm_s=a["approach_speed_mm_s"], accel_mm_s2=a["accel_mm_s2"])
        finally:
            arm.stop()
            arm.close()
    except FlexflipError as exc:
        return CheckReport("arm", False, (*report.lines, f"move check failed: {exc}"))
    return CheckReport("arm", True, (*report.lines, "moved to the observe pose and back"))
