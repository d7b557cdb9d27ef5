"""SerialRegulators: scripted exchanges, then the real serial.Serial against a bridge on a pty."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexflip_cli.backends.hw_config import RegulatorConfig, SerialSettings
from flexflip_cli.backends.serial_regulators import SerialRegulators
from flexflip_cli.errors import HardwareError, SafetyStop
from tests.fakes.serial_fakes import PtyBridge, ScriptedPort, expected_protocol, pty_bridge
from tests.helpers import timed


def config(port: str = "/dev/ttyUSB0", *, max_mpa: float = 0.35, timeout_s: float = 0.2,
           **serial: object) -> RegulatorConfig:
    return RegulatorConfig(
        backend="serial", max_mpa=max_mpa, range_mpa=(0.001, 0.5),
        readback_tolerance_mpa=0.002,
        serial=dataclasses.replace(SerialSettings(port=port, timeout_s=timeout_s), **serial),
    )


def scripted(port: ScriptedPort, cfg: RegulatorConfig | None = None) -> SerialRegulators:
    return SerialRegulators(cfg or config(), serial_factory=lambda *_: port)


# -- scripted exchanges --------------------------------------------------------------------


def test_a_trial_worth_of_commands_is_exactly_the_reference_protocol() -> None:
    with expected_protocol([
        ("VENT", "OK VENT\n"),
        ("ID?", "ID itvbridge 1.2 2\n"),
        ("SET 1 150.0", "OK 1 150.0\n"),
        ("GET 1", "P 1 149.8\n"),
        ("SET 2 300.0", "OK 2 300\n"),
        ("VENT", "OK VENT\n"),
    ]) as port:
        regs = scripted(port)
        assert regs.identify() == "itvbridge 1.2 (2 channels)"
        regs.set_pressure(1, 0.15)
        assert regs.read_pressure(1) == pytest.approx(0.1498)
        regs.set_pressure(2, 0.30)
        regs.close()
    assert port.closed


def test_stale_input_is_flushed_before_each_command() -> None:
    with expected_protocol([("VENT", "OK VENT\n"), ("GET 2", "P 2 12.5\n"), ("VENT", "OK VENT\n")],
                           stale=b"P 2 999.0\nOK VENT\n") as port:
        regs = scripted(port)
        assert regs.read_pressure(2) == pytest.approx(0.0125)
        regs.close()


def test_profile_templates_and_channels_drive_the_wire() -> None:
    cfg = config(
        channels=(3, 4),
        templates={"identify": "*IDN?", "set": "P{ch}={mpa:.4f}", "get": "P{ch}?",
                   "vent": "EXH"},
        replies={"identify": r"^(?P<name>\w+),(?P<version>[\d.]+)$",
                 "set": r"^ACK$", "get": r"^(?P<kpa>[0-9.]+)$", "vent": r"^ACK$",
                 "error": r"^NAK (?P<reason>.*)$"},
    )
    with expected_protocol([
        ("EXH", "ACK\n"), ("*IDN?", "PRB,3.1\n"), ("P4=0.3000", "ACK\n"), ("P4?", "299.0\r\n"),
        ("P3=0.4000", "NAK limit\n"), ("EXH", "ACK\n"), ("EXH", "ACK\n"),
    ]) as port:
        regs = scripted(port, dataclasses.replace(cfg, max_mpa=0.45))
        assert regs.identify() == "PRB 3.1"
        regs.set_pressure(2, 0.3)
        assert regs.read_pressure(2) == pytest.approx(0.299)
        with pytest.raises(HardwareError, match="answered ERR limit"):
            regs.set_pressure(1, 0.4)
        regs.close()


@pytest.mark.parametrize(
    ("p_mpa", "why"),
    [(0.36, "above the limit 0.35 MPa"), (-0.01, "not a pressure >= 0"),
     (float("nan"), "not a pressure >= 0")],
)
def test_out_of_limit_pressures_are_refused_never_clipped(p_mpa: float, why: str) -> None:
    # Nothing but VENT reaches the wire: no SET at all.
    with expected_protocol([("VENT", "OK VENT\n"), ("VENT", "OK VENT\n")]) as port:
        regs = scripted(port)
        with pytest.raises(SafetyStop, match=why):
            regs.set_pressure(1, p_mpa)


def test_regulator_range_caps_a_generous_profile() -> None:
    with expected_protocol([("VENT", "OK VENT\n"), ("VENT", "OK VENT\n")]) as port:
        regs = scripted(port, config(max_mpa=0.8))
        with pytest.raises(SafetyStop, match="above the limit 0.5 MPa"):
            regs.set_pressure(2, 0.6)


@pytest.mark.parametrize(
    ("reply", "why"),
    [(None, "timeout: no reply to 'SET 1 150.0'"),
     ("OK 1 15", r"timeout: .*partial reply b'OK 1 15'"),
     ("ERR overpressure\n", "answered ERR overpressure"),
     ("OK 1 100.0\n", "acknowledged as 100.0 kPa"),
     ("BUSY\n", "unexpected reply to 'SET 1 150.0': 'BUSY'")],
)
def test_every_failed_set_vents_then_raises(reply: str | None, why: str) -> None:
    with expected_protocol([("VENT", "OK VENT\n"), ("SET 1 150.0", reply),
                            ("VENT", "OK VENT\n")]) as port:
        regs = scripted(port)
        with pytest.raises(HardwareError, match=why):
            regs.set_pressure(1, 0.15)


def test_a_bridge_that_fails_the_first_vent_is_closed() -> None:
    with expected_protocol([("VENT", "ERR not ready\n")]) as port:
        with pytest.raises(HardwareError, match="ERR not ready"):
            scripted(port)
    assert port.closed


# -- the real serial.Serial on a pty -------------------------------------------------------


@pytest.fixture
def bridge() -> Iterator[tuple[PtyBridge, str]]:
    b = PtyBridge()
    with pty_bridge(b) as name:
        yield b, name


def test_real_port_round_trip_and_close(bridge: tuple[PtyBridge, str]) -> None:
    b, name = bridge
    regs = SerialRegulators(config(name))
    assert regs.identify() == "itvbridge 1.2 (2 channels)"
    regs.set_pressure(1, 0.15)
    regs.set_pressure(2, 0.30)
    assert regs.read_pressure(2) == pytest.approx(0.30, abs=0.0001)
    regs.close()
    regs.close()
    assert b.kpa == {1: 0.0, 2: 0.0}
    assert b.received[0] == "VENT" and b.received[-1] == "VENT"
    with pytest.raises(HardwareError, match="port is closed"):
        regs.read_pressure(1)


@pytest.mark.parametrize("mode", ["silent", "partial"])
def test_real_port_timeout_is_an_error_not_a_hang(mode: str) -> None:
    with pty_bridge(PtyBridge(mode=mode)) as name:
        with timed() as t, pytest.raises(HardwareError, match="timeout"):
            SerialRegulators(config(name, timeout_s=0.2))
    assert t.within(2 * 0.2), t  # the first command and the vent on the way out, at most


def test_real_port_err_on_set_vents_both_channels() -> None:
    b = PtyBridge()
    with pty_bridge(b) as name:
        regs = SerialRegulators(config(name))
        regs.set_pressure(1, 0.15)
        b.mode, b.err_on = "err", ("SET",)
        with pytest.raises(HardwareError,
                           match="^regulators: 'SET 2 300.0' answered ERR overpressure alarm$"):
            regs.set_pressure(2, 0.3)
        assert b.received[-1] == "VENT" and b.kpa == {1: 0.0, 2: 0.0}
        regs.close()


def test_missing_port_is_a_clear_error() -> None:
    with pytest.raises(HardwareError, match="cannot open /dev/flexflip-no-such-port"):
        SerialRegulators(config("/dev/flexflip-no-such-port"))


def test_no_thread_or_port_left_after_close(bridge: tuple[PtyBridge, str]) -> None:
    _, name = bridge
    before = set(threading.enumerate())
    regs = SerialRegulators(config(name))
    regs.close()
    assert set(threading.enumerate()) <= before
    assert regs._port is None


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(channel=st.sampled_from([1, 2]), p_mpa=st.floats(0.0, 0.35))
def test_accepted_pressures_round_trip_within_the_bridge_resolution(
        bridge: tuple[PtyBridge, str], channel: int, p_mpa: float) -> None:
    b, name = bridge
    with SerialRegulators(config(name)) as regs:
        regs.set_pressure(channel, p_mpa)
        read = regs.read_pressure(channel)
    # Half a DAC step, plus the 0.1 kPa template rounding and the 0.01 kPa reply rounding.
    assert read is not None
    assert abs(read - p_mpa) * 1000.0 <= b.step_kpa / 2 + 0.05 + 0.005 + 1e-9
