"""Two pressure regulators behind a serial DAC bridge speaking a line protocol.

The reference protocol (DESIGN.md) is `ID?`, `SET <ch> <kPa>`, `GET <ch>`, `VENT`, one
`\\n`-terminated reply per command and `ERR <reason>` for anything wrong; the profile may override
each template and reply pattern. Pressures are MPa outside this module, kPa on the wire.
Every error path vents both channels before raising; `close()` vents and closes the port.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any, Protocol

from flexflip_cli.backends.hw_config import RegulatorConfig, SerialSettings
from flexflip_cli.errors import HardwareError, SafetyStop


class SerialPort(Protocol):
    """The part of `serial.Serial` the driver uses."""

    def write(self, data: bytes) -> int | None: ...
    def readline(self) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


SerialFactory = Callable[[str, int, float], SerialPort]


def _open_real_port(port: str, baudrate: int, timeout_s: float) -> SerialPort:
    import serial

    try:
        return serial.Serial(port, baudrate=baudrate, timeout=timeout_s, write_timeout=timeout_s)
    except (serial.SerialException, OSError) as e:
        raise HardwareError(f"regulators: cannot open {port}: {e}") from None


def check_pressure(channel: int, p_mpa: float, limit_mpa: float) -> None:
    """Refuse (SafetyStop) a command that is negative, not a number, or above `limit_mpa`."""
    if channel not in (1, 2):
        raise ValueError(f"regulator channel must be 1 or 2, got {channel!r}")
    if not math.isfinite(p_mpa) or p_mpa < 0.0:
        raise SafetyStop(f"refusing {p_mpa!r} MPa on channel {channel}: not a pressure >= 0")
    if p_mpa > limit_mpa:
        raise SafetyStop(
            f"refusing {p_mpa:g} MPa on channel {channel}: above the limit {limit_mpa:g} MPa "
            "(the lower of the profile's max_mpa and the regulator's range)"
        )


class SerialRegulators:
    """Regulators over a serial bridge; vents on open, on close and on every error."""

    def __init__(self, config: RegulatorConfig, *, serial_factory: SerialFactory | None = None
                 ) -> None:
        if config.serial is None:
            raise HardwareError("regulators: the profile has no [regulators.serial] table")
        self.config = config
        self.settings: SerialSettings = config.serial
        self._replies = {k: re.compile(v) for k, v in self.settings.replies.items()}
        factory = serial_factory or _open_real_port
        s = self.settings
        self._port: SerialPort | None = factory(s.port, s.baudrate, s.timeout_s)
        # Safe start: whatever the bridge held before, both fingers begin deflated.
        try:
            self.vent()
        except BaseException:
            self.close()
            raise

    # -- the wire --------------------------------------------------------------------------

    def _exchange(self, kind: str, **fields: Any) -> re.Match[str]:
        """Send one command and return its parsed reply; HardwareError (after venting) if not."""
        try:
            return self._exchange_once(kind, **fields)
        except HardwareError:
            if kind != "vent":
                self._vent_quietly()
            raise

    def _exchange_once(self, kind: str, **fields: Any) -> re.Match[str]:
        port = self._port
        if port is None:
            raise HardwareError("regulators: port is closed")
        line = self.settings.templates[kind].format(**fields)
        where = self.settings.port
        try:
            # Drop late or unsolicited bytes so this reply cannot be confused with an old one.
            port.reset_input_buffer()
            port.write((line + "\n").encode("ascii"))
            raw = port.readline()
        except (OSError, ValueError) as e:
            raise HardwareError(f"regulators: {where}: {e}") from None
        except Exception as e:  # serial.SerialException, without importing serial here
            raise HardwareError(f"regulators: {where}: {e}") from None
        # pyserial's readline returns what it has when the timeout expires, without raising.
        if not raw.endswith(b"\n"):
            got = f" (partial reply {raw!r})" if raw else ""
            raise HardwareError(
                f"regulators: timeout: no reply to {line!r} from {where} within "
                f"{self.settings.timeout_s:g} s{got}"
            )
        text = raw.decode("ascii", errors="replace").strip()
        err = self._replies["error"].match(text)
        if err:
            raise HardwareError(f"regulators: {line!r} answered ERR {err.group('reason')}")
        m = self._replies[kind].match(text)
        if m is None:
            raise HardwareError(f"regulators: unexpected reply to {line!r}: {text!r}")
        return m

    def _wire_channel(self, channel: int) -> int:
        if channel not in (1, 2):
            raise ValueError(f"regulator channel must be 1 or 2, got {channel!r}")
        return self.settings.channels[channel - 1]

    # -- Regulators ------------------------------------------------------------------------

    def identify(self) -> str:
        """The bridge's name and version as it reports them."""
        m = self._exchange("identify")
        groups = m.groupdict()
        if "name" in groups:
            parts = [groups["name"], groups.get("version") or ""]
            text = " ".join(p for p in parts if p)
            if groups.get("channels"):
                text += f" ({groups['channels']} channels)"
            return text
        return m.group(0)

    def set_pressure(self, channel: int, p_mpa: float) -> None:
        """Command `p_mpa` (MPa) on channel 1 (finger #1) or 2 (finger #2)."""
        try:
            check_pressure(channel, p_mpa, self.config.limit_mpa)
        except (SafetyStop, ValueError):
            self._vent_quietly()
            raise
        ch = self._wire_channel(channel)
        kpa = p_mpa * 1000.0
        m = self._exchange("set", ch=ch, kpa=kpa, mpa=p_mpa)
        echo = m.groupdict()
        tol_kpa = self.config.readback_tolerance_mpa * 1000.0
        if echo.get("ch") is not None and int(echo["ch"]) != ch:
            self._vent_quietly()
            raise HardwareError(f"regulators: SET on channel {ch} acknowledged for {echo['ch']}")
        if echo.get("kpa") is not None and abs(float(echo["kpa"]) - kpa) > tol_kpa:
            self._vent_quietly()
            raise HardwareError(
                f"regulators: SET {kpa:g} kPa on channel {ch} acknowledged as {echo['kpa']} kPa"
            )

    def read_pressure(self, channel: int) -> float | None:
        """The regulator's monitor reading of `channel`, in MPa."""
        ch = self._wire_channel(channel)
        m = self._exchange("get", ch=ch, kpa=0.0, mpa=0.0)
        groups = m.groupdict()
        if groups.get("ch") is not None and int(groups["ch"]) != ch:
            self._vent_quietly()
            raise HardwareError(f"regulators: GET {ch} answered for channel {groups['ch']}")
        return float(groups["kpa"]) / 1000.0

    def vent(self) -> None:
        """Both channels to atmosphere."""
        self._exchange("vent", ch=0, kpa=0.0, mpa=0.0)

    def _vent_quietly(self) -> None:
        try:
            self._exchange_once("vent", ch=0, kpa=0.0, mpa=0.0)
        except HardwareError:
            pass  # the error being raised already says what is wrong with the bridge

    def close(self) -> None:
        """Vent, then close the port; idempotent."""
        if self._port is None:
            return
        try:
            self._vent_quietly()
        finally:
            port, self._port = self._port, None
            try:
                port.close()
            except Exception:  # noqa: BLE001 - closing a port that has gone away
                pass

    def __enter__(self) -> SerialRegulators:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
