"""The real devices a profile names: their validated settings, their preconditions, and each
device built (the rig itself is assembled in rig.py). Hardware libraries are imported by each
backend, lazily, so nothing here needs ur_rtde, pyserial or OpenCV until a real device is built."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from flexflip_cli.backends.hw_config import ArmConfig, DigitalInputConfig, RegulatorConfig, SafetyConfig
from flexflip_cli.errors import HardwareError, InputError

if TYPE_CHECKING:  # the profile validates its device tables with these functions: no import back
    from flexflip_cli.profile import Profile

_ARM_KEYS = ("host", "connect_timeout_s", "speed_mm_s", "accel_mm_s2", "approach_speed_mm_s", "tcp_offset", "rtde_frequency_hz",
             "payload_kg", "payload_cog_m")
_SAFETY_KEYS = ("workspace_min_mm", "workspace_max_mm", "table_z_mm", "min_tcp_height_mm")


def arm_config(prof: Profile) -> ArmConfig:
    arm = prof.section("arm")
    return ArmConfig.from_mapping({k: arm[k] for k in _ARM_KEYS if arm.get(k) is not None}, "arm")


def safety_config(prof: Profile) -> SafetyConfig:
    s = prof.section("safety")
    return SafetyConfig.from_mapping({k: s[k] for k in _SAFETY_KEYS}, "safety")


def regulator_config(prof: Profile, backend: str | None = None) -> RegulatorConfig:
    r = prof.section("regulators")
    d: dict[str, Any] = {
        "backend": backend or prof.data["devices"]["regulators"],
        "max_mpa": r["max_mpa"],
        "range_mpa": r["range_mpa"],
        "readback_tolerance_mpa": r["readback_tolerance_mpa"],
    }
    for sub in ("serial", "ur_analog"):
        if r.get(sub):
            d[sub] = r[sub]
    return RegulatorConfig.from_mapping(d, "regulators", default_host=prof.section("arm")["host"])


def vision_configs(prof: Profile):
    from flexflip_cli.vision.config import CameraConfig, TagConfig

    return CameraConfig.from_mapping(prof.section("camera"), "camera"), TagConfig.from_mapping(prof.section("tag"), "tag")


def validate_device_tables(prof: Profile) -> None:
    """Validate the tables of every real device the profile names (at load, before anything)."""
    devices = prof.data["devices"]
    if devices["arm"] != "mock":
        arm_config(prof)
        safety_config(prof)
    if devices["regulators"] != "mock" or prof.section("regulators").get("serial") or prof.section("regulators").get("ur_analog"):
        regulator_config(prof, None if devices["regulators"] != "mock" else "mock")
    if devices["camera"] != "mock" or devices["localizer"] != "mock" or prof.section("camera") or prof.section("tag"):
        if prof.section("camera") or prof.section("tag") or devices["camera"] != "mock":
            vision_configs(prof)
    if devices["judge"] == "digital_input":
        DigitalInputConfig.from_mapping(prof.section("judge").get("digital_input", {}), "judge.digital_input")


def check_preconditions(prof: Profile) -> None:
    """What each device the profile names needs, checked before a run is created or opened and
    before anything moves: InputError (exit 2) when this set-up cannot work (the operator judge
    without a terminal), HardwareError (exit 3) when a device is not there (no serial port, no
    UR answering RTDE). Nothing here moves the arm or commands a pressure."""
    import os
    import sys
    from pathlib import Path

    devices = prof.devices
    if devices["judge"] == "operator":
        from flexflip_cli.backends.judges import OperatorJudge

        OperatorJudge.check_terminal(lambda: sys.stdin is not None and sys.stdin.isatty())
    if devices["judge"] == "digital_input" and devices["arm"] != "ur_rtde":
        raise InputError("the digital_input judge reads a UR input: it needs devices.arm = \"ur_rtde\"")
    if devices["regulators"] == "serial":
        port = regulator_config(prof).serial.port
        if port.startswith("/"):  # a device path (pyserial also takes URLs and COM names)
            if not Path(port).exists():
                raise HardwareError(f"regulators: serial port {port} does not exist (is the bridge plugged in?)")
            if not os.access(port, os.R_OK | os.W_OK):
                raise HardwareError(f"regulators: no permission to open {port}")
    if devices["camera"] == "opencv" and sys.platform.startswith("linux"):
        device = vision_configs(prof)[0].device
        path = Path(f"/dev/video{device}") if isinstance(device, int) else Path(device)
        if (isinstance(device, int) or device.startswith("/")) and not path.exists():
            raise HardwareError(f"camera: {path} does not exist (is the camera plugged in?)")
    hosts = []
    if devices["arm"] == "ur_rtde":
        hosts.append(arm_config(prof).host)
    if devices["regulators"] == "ur_analog":
        hosts.append(regulator_config(prof).ur_analog.host)
    if hosts:
        from flexflip_cli.backends.ur import probe_rtde

        for host in dict.fromkeys(hosts):
            probe_rtde(host, prof.section("arm")["connect_timeout_s"])


def build_arm(prof: Profile):
    from flexflip_cli.backends.ur import UrArm

    return UrArm(arm_config(prof), safety_config(prof))


def build_regulators(prof: Profile):
    cfg = regulator_config(prof)
    if cfg.backend == "serial":
        from flexflip_cli.backends.serial_regulators import SerialRegulators

        return SerialRegulators(cfg)
    from flexflip_cli.backends.ur_analog import UrAnalogRegulators

    return UrAnalogRegulators(cfg, connect_timeout_s=prof.section("arm")["connect_timeout_s"])


def build_judge(prof: Profile, arm, camera, localizer):
    kind = prof.devices["judge"]
    if kind == "vision":
        from flexflip_cli.vision.judge import VisionJudge

        a = prof.section("arm")
        return VisionJudge(arm, camera, localizer, lift_mm=a["lift_mm"], speed_mm_s=a["approach_speed_mm_s"])
    if kind == "operator":
        from flexflip_cli.backends.judges import OperatorJudge

        return OperatorJudge.from_terminal()
    if kind == "digital_input":
        from flexflip_cli.backends.judges import DigitalInputJudge

        receive = getattr(arm, "receive", None)  # UrArm.receive
        if receive is None:
            raise HardwareError("the digital_input judge needs the UR arm backend (its RTDE receive interface)")
        return DigitalInputJudge.from_config(receive, DigitalInputConfig.from_mapping(prof.section("judge").get("digital_input", {}), "judge.digital_input"))
    raise InputError(f"judge {kind!r} is not a real device")
