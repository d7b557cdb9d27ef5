"""UrAnalogRegulators against the fake RTDE io (whose methods match the installed rtde_io)."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexflip_cli.backends.hw_config import RegulatorConfig, UrAnalogSettings
from flexflip_cli.backends.ur_analog import UrAnalogRegulators, monitor_pressure, output_ratio
from flexflip_cli.errors import HardwareError, SafetyStop
from tests.fakes.fake_rtde import FakeUr
from tests.fakes.listeners import tcp_listener
from tests.helpers import timed


def config(signal: str = "0-10V", *, max_mpa: float = 0.35, **kw: object) -> RegulatorConfig:
    return RegulatorConfig(
        backend="ur_analog", max_mpa=max_mpa, range_mpa=(0.001, 0.5),
        ur_analog=dataclasses.replace(UrAnalogSettings(host="192.168.1.10", signal=signal), **kw),
    )


def open_regs(ur: FakeUr, cfg: RegulatorConfig) -> UrAnalogRegulators:
    return UrAnalogRegulators(cfg, ur.io, receive_factory=ur.receive)


def io_calls(ur: FakeUr) -> list[tuple[str, tuple[object, ...]]]:
    return [c for c in ur.calls if c[0].startswith("setAnalogOutput")]


@pytest.mark.parametrize(
    ("signal", "setter", "ratio_at_0_3"),
    [("0-10V", "setAnalogOutputVoltage", 0.6), ("0-5V", "setAnalogOutputVoltage", 0.3),
     ("4-20mA", "setAnalogOutputCurrent", 0.6)],
)
def test_the_signal_span_decides_setter_and_ratio(signal: str, setter: str,
                                                  ratio_at_0_3: float) -> None:
    ur = FakeUr()
    regs = open_regs(ur, config(signal, outputs=(1, 0)))
    # Opening vents both outputs.
    assert io_calls(ur) == [(setter, (1, 0.0)), (setter, (0, 0.0))]
    regs.set_pressure(1, 0.3)
    assert ur.calls[-1][0] == setter
    out, ratio = ur.calls[-1][1]
    assert out == 1 and ratio == pytest.approx(ratio_at_0_3)
    assert regs.read_pressure(1) is None
    regs.close()
    assert ur.analog_out == {0: (setter.removeprefix("setAnalogOutput").lower(), 0.0),
                             1: (setter.removeprefix("setAnalogOutput").lower(), 0.0)}
    assert "io.disconnect" in ur.names()


def test_physical_values_of_the_mapping() -> None:
    # 0.15 MPa on an ITV0030 (0.5 MPa full scale): 3 V of 10, 1.5 V of 5, 8.8 mA of 4-20.
    assert output_ratio(0.15, "0-10V", 0.5) * 10.0 == pytest.approx(3.0)
    assert output_ratio(0.15, "0-5V", 0.5) * 10.0 == pytest.approx(1.5)
    assert 4.0 + 16.0 * output_ratio(0.15, "4-20mA", 0.5) == pytest.approx(8.8)
    assert monitor_pressure(2.2, "1-5V", 0.5) == pytest.approx(0.15)


@given(st.sampled_from(["0-5V", "0-10V", "4-20mA"]), st.floats(0.0, 0.5))
def test_ratio_stays_in_the_ur_span_and_the_regulator_span(signal: str, p_mpa: float) -> None:
    r = output_ratio(p_mpa, signal, 0.5)
    assert 0.0 <= r <= (0.5 if signal == "0-5V" else 1.0) + 1e-12


@pytest.mark.parametrize("p_mpa", [0.36, -0.1])
def test_out_of_limit_is_refused_and_vents(p_mpa: float) -> None:
    ur = FakeUr()
    regs = open_regs(ur, config())
    regs.set_pressure(2, 0.2)
    with pytest.raises(SafetyStop):
        regs.set_pressure(1, p_mpa)
    assert ur.analog_out == {0: ("voltage", 0.0), 1: ("voltage", 0.0)}
    assert all(abs(r) <= 0.7 for _, (_, r) in io_calls(ur))


def test_refused_write_vents_and_raises() -> None:
    ur = FakeUr()
    regs = open_regs(ur, config())
    ur.io_returns = False
    with pytest.raises(HardwareError, match=r"setAnalogOutputVoltage\(0, 0.3000\) was refused"):
        regs.set_pressure(1, 0.15)
    assert io_calls(ur)[-2:] == [("setAnalogOutputVoltage", (0, 0.0)),
                                 ("setAnalogOutputVoltage", (1, 0.0))]


def test_readback_from_the_monitor_inputs() -> None:
    ur = FakeUr(analog_in=[2.2, 3.4])
    regs = open_regs(ur, config(monitor_inputs=(0, 1), monitor_signal="1-5V"))
    assert regs.read_pressure(1) == pytest.approx(0.15)
    assert regs.read_pressure(2) == pytest.approx(0.30)
    regs.close()
    assert "receive.disconnect" in ur.names()


def test_real_io_against_a_silent_controller_times_out() -> None:
    with tcp_listener("silent") as host:
        cfg = config()
        cfg = dataclasses.replace(cfg, ur_analog=dataclasses.replace(cfg.ur_analog, host=host))
        with timed() as t, pytest.raises(HardwareError, match=f"no RTDE answer from {host}:30004 within 0.4 s"):
            UrAnalogRegulators(cfg, connect_timeout_s=0.4)
    assert 0.4 * 0.95 <= t.elapsed_s and t.within(0.4), t


def test_an_interface_whose_link_broke_is_never_disconnected() -> None:
    # ur_rtde's IO interface ends the process (std::terminate) when disconnected, or destroyed,
    # on a dead socket: after a write failed on a lost link it is left alone.
    ur = FakeUr()
    regs = open_regs(ur, config())
    ur.io_raises = True
    with pytest.raises(HardwareError, match=r"setAnalogOutputVoltage\(0\) failed: write: Broken pipe"):
        regs.set_pressure(1, 0.15)
    regs.close()
    assert "io.disconnect" not in [name for name, _ in ur.calls]
    healthy = FakeUr()
    open_regs(healthy, config()).close()
    assert "io.disconnect" in [name for name, _ in healthy.calls]
