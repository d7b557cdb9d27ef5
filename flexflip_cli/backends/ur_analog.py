"""Two pressure regulators driven by the UR controller's standard analog outputs.

The mapping, for a regulator whose output is proportional to its command signal with full scale
at the top of its range (SMC ITV0030: 0.5 MPa at full signal):

    f = p_mpa / range_max_mpa          the fraction of the regulator's command span
    "0-10V":  UR voltage ratio = f     (UR's voltage span is 0–10 V)
    "0-5V":   UR voltage ratio = f / 2 (never more than 0.5, i.e. 5 V)
    "4-20mA": UR current ratio = f     (UR's current span is 4–20 mA: 4 mA = 0 MPa)

so 0 MPa (vent) is 0 V or 4 mA. The regulator cannot regulate below its range minimum
(0.001 MPa for an ITV0030); such small commands are sent as computed and give ~0.
Readback, if `monitor_inputs` is set, comes from the UR's standard analog inputs wired to the
regulators' monitor outputs (V for voltage spans, mA for 4–20 mA, as RTDE reports them).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flexflip_cli.backends.hw_config import RegulatorConfig, UrAnalogSettings
from flexflip_cli.backends.serial_regulators import check_pressure
from flexflip_cli.backends.ur import (
    RTDE_PORT,
    _real_io,
    _real_receive,
    abandon,
    construct_with_watchdog,
    disconnect_quietly,
    probe_rtde,
    rehearse_connect,
)
from flexflip_cli.errors import HardwareError

# signal span -> (RTDE setter, UR ratio per unit of regulator fraction f)
_OUTPUT_SPANS: dict[str, tuple[str, float]] = {
    "0-10V": ("setAnalogOutputVoltage", 1.0),
    "0-5V": ("setAnalogOutputVoltage", 0.5),
    "4-20mA": ("setAnalogOutputCurrent", 1.0),
}
# monitor span -> (signal at 0 MPa, signal at range max), in V or mA
_MONITOR_SPANS: dict[str, tuple[float, float]] = {
    "0-5V": (0.0, 5.0), "1-5V": (1.0, 5.0), "0-10V": (0.0, 10.0), "4-20mA": (4.0, 20.0),
}
# Default connection timeout when the regulator config carries none of its own (s).
DEFAULT_CONNECT_TIMEOUT_S = 2.0


def output_ratio(p_mpa: float, signal: str, range_max_mpa: float) -> float:
    """The UR analog output ratio [0, 1] that commands `p_mpa` on a regulator with `signal`."""
    _setter, scale = _OUTPUT_SPANS[signal]
    return scale * p_mpa / range_max_mpa


def monitor_pressure(reading: float, signal: str, range_max_mpa: float) -> float:
    """Pressure (MPa) from a monitor-output reading in V or mA."""
    lo, hi = _MONITOR_SPANS[signal]
    return (reading - lo) / (hi - lo) * range_max_mpa


class UrAnalogRegulators:
    """Regulators on the UR's analog outputs; vents on open, on close and on every error."""

    def __init__(
        self,
        config: RegulatorConfig,
        io_factory: Callable[[str], Any] | None = None,
        *,
        receive_factory: Callable[[str], Any] | None = None,
        connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    ) -> None:
        if config.ur_analog is None:
            raise HardwareError("regulators: the profile has no [regulators.ur_analog] table")
        self.config = config
        self.settings: UrAnalogSettings = config.ur_analog
        host = self.settings.host
        where = f"{host}:{RTDE_PORT}"
        if io_factory is None:
            probe_rtde(host, connect_timeout_s)
            rehearse_connect("io", host, -1.0, connect_timeout_s)
        if receive_factory is None and self.settings.monitor_inputs is not None:
            rehearse_connect("receive", host, -1.0, connect_timeout_s)
        make_io = io_factory or _real_io
        self._receive: Any = None
        self._io_broken = False  # a write failed on a lost link: the interface must not be closed
        self._io: Any = construct_with_watchdog(
            lambda: make_io(host), connect_timeout_s, f"RTDE io at {where}", disconnect_quietly)
        try:
            if self.settings.monitor_inputs is not None:
                make_receive = receive_factory or (lambda h: _real_receive(h, -1.0))
                self._receive = construct_with_watchdog(
                    lambda: make_receive(host), connect_timeout_s, f"RTDE receive at {where}",
                    disconnect_quietly)
            self.vent()
        except BaseException:
            self.close()
            raise

    def _write(self, channel: int, ratio: float) -> None:
        io = self._io
        if io is None:
            raise HardwareError("regulators: UR analog outputs are closed")
        setter, _scale = _OUTPUT_SPANS[self.settings.signal]
        output = self.settings.outputs[channel - 1]
        try:
            accepted = getattr(io, setter)(output, ratio)
        except RuntimeError as e:
            self._io_broken = True
            raise HardwareError(f"regulators: {setter}({output}) failed: {e}") from e
        if not accepted:
            raise HardwareError(f"regulators: {setter}({output}, {ratio:.4f}) was refused")

    def set_pressure(self, channel: int, p_mpa: float) -> None:
        """Command `p_mpa` (MPa) on channel 1 (finger #1) or 2 (finger #2)."""
        try:
            check_pressure(channel, p_mpa, self.config.limit_mpa)
            self._write(channel, output_ratio(p_mpa, self.settings.signal,
                                              self.config.range_mpa[1]))
        except BaseException:
            self._vent_quietly()
            raise

    def read_pressure(self, channel: int) -> float | None:
        """The regulator's monitor output read on the UR's analog input (MPa), or None."""
        if channel not in (1, 2):
            raise ValueError(f"regulator channel must be 1 or 2, got {channel!r}")
        if self.settings.monitor_inputs is None or self._receive is None:
            return None
        n = self.settings.monitor_inputs[channel - 1]
        try:
            reading = float(getattr(self._receive, f"getStandardAnalogInput{n}")())
        except RuntimeError as e:
            self._vent_quietly()
            raise HardwareError(f"regulators: reading analog input {n} failed: {e}") from e
        return monitor_pressure(reading, self.settings.monitor_signal, self.config.range_mpa[1])

    def vent(self) -> None:
        """Both outputs to 0 MPa (0 V or 4 mA); tries both even if the first fails."""
        errors: list[HardwareError] = []
        for channel in (1, 2):
            try:
                self._write(channel, 0.0)
            except HardwareError as e:
                errors.append(e)
        if errors:
            raise errors[0]

    def _vent_quietly(self) -> None:
        try:
            self.vent()
        except HardwareError:
            pass

    def close(self) -> None:
        """Vent, then disconnect; idempotent."""
        if self._io is not None:
            self._vent_quietly()
        io, receive = self._io, self._receive
        self._io = self._receive = None
        if io is not None:
            if self._io_broken:
                abandon(io)
            else:
                disconnect_quietly(io)
        if receive is not None:
            disconnect_quietly(receive)

    def __enter__(self) -> UrAnalogRegulators:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
