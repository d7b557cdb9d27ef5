"""Validated settings of the real devices, built from a profile's TOML tables.

Each `from_mapping(d, where)` checks keys, types and values and raises `ProfileError` naming the
key (`arm.connect_timeout_s: must be > 0`); unknown keys are errors, so a typo never silently
falls back to a default. Units are in the names: mm, mm/s, MPa, s.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from flexflip_cli.errors import ProfileError

_MISSING: Any = object()

SIGNAL_SPANS = ("0-5V", "0-10V", "4-20mA")
MONITOR_SPANS = ("0-5V", "1-5V", "0-10V", "4-20mA")

# The reference line protocol (DESIGN.md); a profile may override any entry for its firmware.
DEFAULT_TEMPLATES: dict[str, str] = {
    "identify": "ID?",
    "set": "SET {ch} {kpa:.1f}",
    "get": "GET {ch}",
    "vent": "VENT",
}
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
DEFAULT_REPLIES: dict[str, str] = {
    "identify": r"^ID (?P<name>\S+) (?P<version>\S+) (?P<channels>\d+)$",
    "set": rf"^OK (?P<ch>\d+) (?P<kpa>{_NUM})$",
    "get": rf"^P (?P<ch>\d+) (?P<kpa>{_NUM})$",
    "vent": r"^OK VENT$",
    "error": r"^ERR ?(?P<reason>.*)$",
}
# Named groups each reply pattern must offer so the driver can read it.
_REPLY_GROUPS: dict[str, tuple[str, ...]] = {
    "identify": (),
    "set": (),
    "get": ("kpa",),
    "vent": (),
    "error": ("reason",),
}


class _Table:
    """Reads one TOML table, remembering which keys were used so leftovers can be refused."""

    def __init__(self, d: Any, where: str) -> None:
        if not isinstance(d, Mapping):
            raise ProfileError(f"{where}: must be a table, got {type(d).__name__}")
        self.d = d
        self.where = where
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def _get(self, name: str, default: Any) -> Any:
        self.used.add(name)
        if name in self.d:
            return self.d[name]
        if default is _MISSING:
            raise ProfileError(f"{self.key(name)}: required")
        return default

    def num(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
    ) -> Any:
        v = self._get(name, default)
        if v is None and default is None:
            return None
        return _check_num(v, self.key(name), gt=gt, ge=ge, le=le)

    def integer(self, name: str, default: Any = _MISSING, *, ge: int | None = None,
                le: int | None = None) -> Any:
        v = self._get(name, default)
        if v is None and default is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise ProfileError(f"{self.key(name)}: must be an integer, got {v!r}")
        if ge is not None and v < ge:
            raise ProfileError(f"{self.key(name)}: must be >= {ge}, got {v}")
        if le is not None and v > le:
            raise ProfileError(f"{self.key(name)}: must be <= {le}, got {v}")
        return v

    def string(self, name: str, default: Any = _MISSING, *,
               choices: tuple[str, ...] | None = None) -> Any:
        v = self._get(name, default)
        if v is None and default is None:
            return None
        if not isinstance(v, str) or not v:
            raise ProfileError(f"{self.key(name)}: must be a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            raise ProfileError(f"{self.key(name)}: must be one of {', '.join(choices)}; got {v!r}")
        return v

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        v = self._get(name, default)
        if not isinstance(v, bool):
            raise ProfileError(f"{self.key(name)}: must be true or false, got {v!r}")
        return v

    def nums(self, name: str, length: int, default: Any = _MISSING) -> Any:
        v = self._get(name, default)
        if v is None and default is None:
            return None
        if not isinstance(v, (list, tuple)) or len(v) != length:
            raise ProfileError(f"{self.key(name)}: must be a list of {length} numbers, got {v!r}")
        return tuple(_check_num(x, f"{self.key(name)}[{i}]") for i, x in enumerate(v))

    def ints(self, name: str, length: int, default: Any = _MISSING, *, ge: int = 0,
             le: int | None = None) -> Any:
        v = self._get(name, default)
        if v is None and default is None:
            return None
        if (not isinstance(v, (list, tuple)) or len(v) != length
                or any(isinstance(x, bool) or not isinstance(x, int) for x in v)):
            raise ProfileError(f"{self.key(name)}: must be a list of {length} integers, got {v!r}")
        for x in v:
            if x < ge or (le is not None and x > le):
                bound = f"{ge}..{le}" if le is not None else f">= {ge}"
                raise ProfileError(f"{self.key(name)}: entries must be {bound}, got {x}")
        return tuple(v)

    def sub(self, name: str) -> _Table | None:
        self.used.add(name)
        if name not in self.d:
            return None
        return _Table(self.d[name], self.key(name))

    def finish(self) -> None:
        unknown = sorted(set(self.d) - self.used)
        if unknown:
            raise ProfileError(f"{self.key(unknown[0])}: unknown key")


def bound_problem(f: float, *, gt: float | None = None, ge: float | None = None,
                  le: float | None = None) -> str | None:
    """What is wrong with a number against its bounds ("must be > 0, got -5"); None if nothing.
    The one wording of a bound, for these settings and the profile's schema alike."""
    if gt is not None and not f > gt:
        return f"must be > {gt:g}, got {f:g}"
    if ge is not None and not f >= ge:
        return f"must be >= {ge:g}, got {f:g}"
    if le is not None and not f <= le:
        return f"must be <= {le:g}, got {f:g}"
    return None


def _check_num(v: Any, key: str, *, gt: float | None = None, ge: float | None = None,
               le: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProfileError(f"{key}: must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ProfileError(f"{key}: must be finite, got {v!r}")
    problem = bound_problem(f, gt=gt, ge=ge, le=le)
    if problem:
        raise ProfileError(f"{key}: {problem}")
    return f


# The defaults of the profile's [arm] and [safety] keys that the real arm uses: the one set,
# used by the profile's schema (profile.py) and by these configurations alike.
ARM_DEFAULTS: dict[str, Any] = {
    "connect_timeout_s": 2.0,
    "speed_mm_s": 250.0,
    "accel_mm_s2": 1000.0,
    "approach_speed_mm_s": 50.0,
    "tcp_offset": (0.0,) * 6,
    "rtde_frequency_hz": None,  # None: ur_rtde chooses (500 Hz on e-Series, 125 Hz on CB3)
    "payload_kg": None,  # None: the controller keeps its installation's payload
}
SAFETY_DEFAULTS: dict[str, Any] = {"table_z_mm": 0.0}
# Their bounds (exclusive lower, inclusive upper): UR's tool speed limit is 1 m/s (5 m/s²
# acceleration) in normal mode; ur_rtde's RTDE frequency is at most 500 Hz (e-Series).
ARM_BOUNDS: dict[str, tuple[float, float]] = {
    "connect_timeout_s": (0.0, 60.0),
    "speed_mm_s": (0.0, 1000.0),
    "accel_mm_s2": (0.0, 5000.0),
    "approach_speed_mm_s": (0.0, 1000.0),
    "rtde_frequency_hz": (0.0, 500.0),
    "payload_kg": (0.0, 50.0),
}


def safety_limits_problem(workspace_min_mm: Sequence[float], workspace_max_mm: Sequence[float],
                          table_z_mm: float, min_tcp_height_mm: float, where: str = "safety") -> str | None:
    """What makes a set of limits impossible (a box inside out, a floor above the box); None if
    nothing. The one rule, for the profile's schema and the real arm's settings alike."""
    for i, (axis, lo, hi) in enumerate(zip("xyz", workspace_min_mm, workspace_max_mm)):
        if not lo < hi:
            return f"{where}.workspace_min_mm: {axis} min {lo:g} is not below {where}.workspace_max_mm[{i}] ({hi:g})"
    if table_z_mm + min_tcp_height_mm > workspace_max_mm[2]:
        return (f"{where}.min_tcp_height_mm: table_z_mm + min_tcp_height_mm "
                f"({table_z_mm + min_tcp_height_mm:g}) is above workspace_max_mm z ({workspace_max_mm[2]:g})")
    return None


@dataclass(frozen=True)
class ArmConfig:
    """How to reach and drive the UR arm; speeds in mm/s, tcp_offset as a UR pose (m, rad)."""

    host: str
    connect_timeout_s: float = ARM_DEFAULTS["connect_timeout_s"]
    speed_mm_s: float = ARM_DEFAULTS["speed_mm_s"]
    accel_mm_s2: float = ARM_DEFAULTS["accel_mm_s2"]
    approach_speed_mm_s: float = ARM_DEFAULTS["approach_speed_mm_s"]
    tcp_offset: tuple[float, float, float, float, float, float] = ARM_DEFAULTS["tcp_offset"]
    rtde_frequency_hz: float | None = ARM_DEFAULTS["rtde_frequency_hz"]
    # The hand's mass (kg) and centre of gravity from the flange (m); set before the first move.
    payload_kg: float | None = ARM_DEFAULTS["payload_kg"]
    payload_cog_m: tuple[float, float, float] | None = None

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str = "arm") -> ArmConfig:
        t = _Table(d, where)
        a, b = ARM_DEFAULTS, ARM_BOUNDS

        def bounded(key: str) -> Any:
            return t.num(key, a[key], gt=b[key][0], le=b[key][1])

        cfg = cls(
            host=t.string("host"),
            connect_timeout_s=bounded("connect_timeout_s"),
            speed_mm_s=bounded("speed_mm_s"),
            accel_mm_s2=bounded("accel_mm_s2"),
            approach_speed_mm_s=bounded("approach_speed_mm_s"),
            tcp_offset=t.nums("tcp_offset", 6, a["tcp_offset"]),
            rtde_frequency_hz=bounded("rtde_frequency_hz"),
            payload_kg=bounded("payload_kg"),
            payload_cog_m=t.nums("payload_cog_m", 3, None),
        )
        t.finish()
        return cfg


def pose_limit_problems(t_mm: tuple[float, float, float], workspace_min_mm: tuple[float, ...],
                        workspace_max_mm: tuple[float, ...], table_z_mm: float,
                        min_tcp_height_mm: float) -> list[str]:
    """Every way a TCP position (base frame, mm) leaves the workspace box or comes nearer the
    table than the minimum height; [] if none. The one check of a pose against the limits."""
    x, y, z = t_mm
    if (workspace_min_mm[0] <= x <= workspace_max_mm[0] and workspace_min_mm[1] <= y <= workspace_max_mm[1]
            and workspace_min_mm[2] <= z <= workspace_max_mm[2] and z - table_z_mm >= min_tcp_height_mm):
        return []  # the common case, first and cheaply: a sweep checks two poses per trial (NaN fails it)
    problems: list[str] = []
    for axis, v, lo, hi in zip("xyz", t_mm, workspace_min_mm, workspace_max_mm):
        if not lo <= v <= hi:
            problems.append(f"{axis} = {v:.1f} mm outside the workspace [{lo:g}, {hi:g}] mm")
    height_mm = t_mm[2] - table_z_mm
    if height_mm < min_tcp_height_mm:
        problems.append(f"TCP {height_mm:.1f} mm over the table, below the minimum {min_tcp_height_mm:g} mm")
    return problems


@dataclass(frozen=True)
class SafetyConfig:
    """Where the TCP may go: a workspace box in the base frame (mm) and a floor over the table."""

    workspace_min_mm: tuple[float, float, float]
    workspace_max_mm: tuple[float, float, float]
    table_z_mm: float
    min_tcp_height_mm: float

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str = "safety") -> SafetyConfig:
        t = _Table(d, where)
        lo = t.nums("workspace_min_mm", 3)
        hi = t.nums("workspace_max_mm", 3)
        cfg = cls(
            workspace_min_mm=lo,
            workspace_max_mm=hi,
            table_z_mm=t.num("table_z_mm", SAFETY_DEFAULTS["table_z_mm"]),
            min_tcp_height_mm=t.num("min_tcp_height_mm", ge=0.0),
        )
        t.finish()
        problem = safety_limits_problem(lo, hi, cfg.table_z_mm, cfg.min_tcp_height_mm, where)
        if problem:
            raise ProfileError(problem)
        return cfg


@dataclass(frozen=True)
class SerialSettings:
    """The serial DAC bridge: port, line settings, channel numbers on the wire, protocol."""

    port: str
    baudrate: int = 115200
    timeout_s: float = 0.5
    channels: tuple[int, int] = (1, 2)
    templates: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_TEMPLATES))
    replies: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_REPLIES))

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str) -> SerialSettings:
        t = _Table(d, where)
        port = t.string("port")
        baudrate = t.integer("baudrate", 115200, ge=300, le=4_000_000)
        timeout_s = t.num("timeout_s", 0.5, gt=0.0, le=30.0)
        channels = t.ints("channels", 2, (1, 2), ge=0, le=255)
        templates = dict(DEFAULT_TEMPLATES)
        tt = t.sub("templates")
        if tt is not None:
            for name in DEFAULT_TEMPLATES:
                if name in tt.d:
                    templates[name] = tt.string(name)
            tt.finish()
        for name, tpl in templates.items():
            try:
                tpl.format(ch=1, kpa=100.0, mpa=0.1)
            except (KeyError, IndexError, ValueError) as e:
                raise ProfileError(
                    f"{where}.templates.{name}: bad template {tpl!r} (fields: ch, kpa, mpa): {e}"
                ) from None
        replies = dict(DEFAULT_REPLIES)
        rt = t.sub("replies")
        if rt is not None:
            for name in DEFAULT_REPLIES:
                if name in rt.d:
                    replies[name] = rt.string(name)
            rt.finish()
        for name, pattern in replies.items():
            try:
                rx = re.compile(pattern)
            except re.error as e:
                raise ProfileError(f"{where}.replies.{name}: bad pattern: {e}") from None
            missing = [g for g in _REPLY_GROUPS[name] if g not in rx.groupindex]
            if missing:
                raise ProfileError(
                    f"{where}.replies.{name}: pattern needs the named group(s) "
                    + ", ".join(f"(?P<{g}>...)" for g in missing)
                )
        t.finish()
        if channels[0] == channels[1]:
            raise ProfileError(f"{where}.channels: the two channels must differ")
        return cls(port, baudrate, timeout_s, channels, templates, replies)


@dataclass(frozen=True)
class UrAnalogSettings:
    """The UR controller's two analog outputs driving the regulators' command inputs."""

    host: str
    # The command span depends on the regulator's model code: always from the profile.
    signal: str
    outputs: tuple[int, int] = (0, 1)
    monitor_inputs: tuple[int, int] | None = None
    monitor_signal: str = "1-5V"

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str,
                     default_host: str | None = None) -> UrAnalogSettings:
        t = _Table(d, where)
        host = t.string("host", default_host)
        if host is None:
            raise ProfileError(f"{t.key('host')}: required (or give arm.host)")
        cfg = cls(
            host=host,
            outputs=t.ints("outputs", 2, (0, 1), ge=0, le=1),
            signal=t.string("signal", choices=SIGNAL_SPANS),
            monitor_inputs=t.ints("monitor_inputs", 2, None, ge=0, le=1),
            monitor_signal=t.string("monitor_signal", "1-5V", choices=MONITOR_SPANS),
        )
        t.finish()
        if cfg.outputs[0] == cfg.outputs[1]:
            raise ProfileError(f"{where}.outputs: the two outputs must differ")
        return cfg


@dataclass(frozen=True)
class RegulatorConfig:
    """The two pressure regulators: limits in MPa, and the settings of the chosen backend."""

    backend: str
    max_mpa: float
    range_mpa: tuple[float, float] = (0.001, 0.5)
    readback_tolerance_mpa: float = 0.01
    serial: SerialSettings | None = None
    ur_analog: UrAnalogSettings | None = None

    @property
    def limit_mpa(self) -> float:
        """The highest pressure ever commanded: the lower of the profile's and the regulator's."""
        return min(self.max_mpa, self.range_mpa[1])

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str = "regulators",
                     default_host: str | None = None) -> RegulatorConfig:
        t = _Table(d, where)
        backend = t.string("backend", choices=("serial", "ur_analog", "mock"))
        max_mpa = t.num("max_mpa", gt=0.0)
        rng = t.nums("range_mpa", 2, (0.001, 0.5))
        if not 0.0 <= rng[0] < rng[1]:
            raise ProfileError(f"{t.key('range_mpa')}: must be [min, max] with 0 <= min < max")
        tol = t.num("readback_tolerance_mpa", 0.01, gt=0.0)
        serial = ur_analog = None
        st = t.sub("serial")
        if st is not None:
            serial = SerialSettings.from_mapping(st.d, st.where)
        at = t.sub("ur_analog")
        if at is not None:
            ur_analog = UrAnalogSettings.from_mapping(at.d, at.where, default_host)
        t.finish()
        if backend == "serial" and serial is None:
            raise ProfileError(f"{where}.serial: required when backend = \"serial\"")
        if backend == "ur_analog" and ur_analog is None:
            raise ProfileError(f"{where}.ur_analog: required when backend = \"ur_analog\"")
        return cls(backend, max_mpa, rng, tol, serial, ur_analog)


@dataclass(frozen=True)
class DigitalInputConfig:
    """A UR digital input that says whether the grasp succeeded (0–7 standard, 8–15
    configurable, 16–17 tool, as `getDigitalInState` numbers them)."""

    bit: int
    success_when: bool = True

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str = "judge.digital_input"
                     ) -> DigitalInputConfig:
        t = _Table(d, where)
        cfg = cls(bit=t.integer("bit", ge=0, le=17),
                  success_when=t.boolean("success_when", True))
        t.finish()
        return cfg
