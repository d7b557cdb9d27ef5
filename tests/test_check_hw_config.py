"""hw_config: the example tables validate, and every bad key is named in the error."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from typing import Any

import pytest

from flexflip_cli.backends.hw_config import (
    ArmConfig,
    DigitalInputConfig,
    RegulatorConfig,
    SafetyConfig,
)
from flexflip_cli.errors import ProfileError


def example() -> dict[str, Any]:
    text = resources.files("flexflip_cli.backends").joinpath("example_profile_tables.toml")
    return tomllib.loads(text.read_text())


def test_example_tables_validate() -> None:
    d = example()
    arm = ArmConfig.from_mapping(d["arm"])
    assert arm.host == "192.168.1.10" and arm.connect_timeout_s == 2.0
    assert arm.rtde_frequency_hz is None
    safety = SafetyConfig.from_mapping(d["safety"])
    assert safety.min_tcp_height_mm == 100.0
    reg = RegulatorConfig.from_mapping(d["regulators"], default_host=arm.host)
    assert reg.backend == "serial" and reg.serial is not None
    assert reg.serial.port == "/dev/ttyUSB0" and reg.serial.channels == (1, 2)
    assert reg.limit_mpa == 0.35
    assert reg.serial.templates["set"].format(ch=2, kpa=150.0) == "SET 2 150.0"
    assert DigitalInputConfig.from_mapping(d["judge"]["digital_input"]).bit == 0


@pytest.mark.parametrize(
    ("table", "key", "value", "message"),
    [
        ("arm", "connect_timeout_s", 0, "arm.connect_timeout_s: must be > 0"),
        ("arm", "connect_timeout_s", True, "arm.connect_timeout_s: must be a number"),
        ("arm", "speed_mm_s", -5.0, "arm.speed_mm_s: must be > 0"),
        ("arm", "tcp_offset", [0.0, 0.0], "arm.tcp_offset: must be a list of 6 numbers"),
        ("arm", "host", "", "arm.host: must be a non-empty string"),
        ("arm", "hots", "x", "arm.hots: unknown key"),
        ("safety", "min_tcp_height_mm", -1.0, "safety.min_tcp_height_mm: must be >= 0"),
        ("safety", "workspace_max_mm", [900.0, -950.0, 600.0], "safety.workspace_max_mm[1]"),
        ("regulators", "max_mpa", 0.0, "regulators.max_mpa: must be > 0"),
        ("regulators", "backend", "dac", "regulators.backend: must be one of"),
        ("regulators", "range_mpa", [0.5, 0.1], "regulators.range_mpa: must be [min, max]"),
    ],
)
def test_bad_value_names_the_key(table: str, key: str, value: Any, message: str) -> None:
    d = example()
    d[table][key] = value
    cls = {"arm": ArmConfig, "safety": SafetyConfig, "regulators": RegulatorConfig}[table]
    with pytest.raises(ProfileError) as err:
        cls.from_mapping(d[table])
    assert message in str(err.value)


def test_missing_required_key() -> None:
    d = example()
    del d["arm"]["host"]
    with pytest.raises(ProfileError, match=r"^arm\.host: required$"):
        ArmConfig.from_mapping(d["arm"])


def test_nested_serial_errors_name_the_path() -> None:
    d = example()
    d["regulators"]["serial"]["baudrate"] = 9600.5
    with pytest.raises(ProfileError, match=r"regulators\.serial\.baudrate: must be an integer"):
        RegulatorConfig.from_mapping(d["regulators"])
    d = example()
    d["regulators"]["serial"]["templates"] = {"set": "SET {chan} {kpa}"}
    with pytest.raises(ProfileError, match=r"regulators\.serial\.templates\.set: bad template"):
        RegulatorConfig.from_mapping(d["regulators"])
    d = example()
    d["regulators"]["serial"]["replies"] = {"get": r"^P (\d+) ([0-9.]+)$"}
    with pytest.raises(ProfileError, match=r"regulators\.serial\.replies\.get: .*kpa"):
        RegulatorConfig.from_mapping(d["regulators"])
    d = example()
    d["regulators"]["serial"]["templates"] = {"sett": "X"}
    with pytest.raises(ProfileError, match=r"regulators\.serial\.templates\.sett: unknown key"):
        RegulatorConfig.from_mapping(d["regulators"])


def test_ur_analog_needs_the_signal_span_and_takes_the_arm_host() -> None:
    d = copy.deepcopy(example()["regulators"])
    d["backend"] = "ur_analog"
    del d["serial"]
    with pytest.raises(ProfileError, match=r"regulators\.ur_analog: required"):
        RegulatorConfig.from_mapping(d, default_host="192.168.1.10")
    d["ur_analog"] = {"outputs": [0, 1]}
    with pytest.raises(ProfileError, match=r"regulators\.ur_analog\.signal: required"):
        RegulatorConfig.from_mapping(d, default_host="192.168.1.10")
    d["ur_analog"] = {"signal": "0-10V"}
    with pytest.raises(ProfileError, match=r"regulators\.ur_analog\.host: required"):
        RegulatorConfig.from_mapping(d)
    cfg = RegulatorConfig.from_mapping(d, default_host="192.168.1.10")
    assert cfg.ur_analog is not None and cfg.ur_analog.host == "192.168.1.10"
    d["ur_analog"] = {"signal": "0-12V"}
    with pytest.raises(ProfileError, match=r"regulators\.ur_analog\.signal: must be one of"):
        RegulatorConfig.from_mapping(d, default_host="h")


def test_limit_is_the_lower_of_profile_and_regulator() -> None:
    d = example()["regulators"]
    d["max_mpa"] = 0.9
    assert RegulatorConfig.from_mapping(d).limit_mpa == 0.5
