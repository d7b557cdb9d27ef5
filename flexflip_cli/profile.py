"""Hardware profiles: a TOML schema, its validation, and the safety limits it sets.

Every key is known: unknown keys, wrong types and impossible values are `ProfileError`s whose
message names the key (`regulators.p2_mpa: 0.6 MPa is above the regulator's range (0.5)`).
Tables owned by a device module (`camera`, `tag`, `hand`, `mechanics`) are kept as given and
validated by that module when its device is built.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any, Callable


from flexflip_cli.backends.hw_config import (
    ARM_BOUNDS, ARM_DEFAULTS, SAFETY_DEFAULTS, bound_problem, pose_limit_problems, safety_limits_problem,
)  # fmt: skip
from flexflip_cli.backends.surrogate import SurrogateOutcome
from flexflip_cli.errors import ProfileError, SafetyError
from flexflip_cli.geometry import Pose, hand_targets

DEVICE_CHOICES = {
    "arm": ("mock", "ur_rtde"),
    "regulators": ("mock", "serial", "ur_analog"),
    "camera": ("mock", "opencv"),
    "localizer": ("mock", "apriltag"),
    "judge": ("mock", "vision", "operator", "digital_input"),
}
OUTCOME_MODELS = ("surrogate", "mechanics")
PHASES = ("move", "localize", "fix", "flex", "judge", "reset")


# --- a small schema language -------------------------------------------------------------


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vector(n: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, list) and len(v) == n and all(_number(e) for e in v)


_KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "str": (lambda v: isinstance(v, str), "a string"),
    "float": (_number, "a number"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "vec2": (_vector(2), "a list of 2 numbers"),
    "vec3": (_vector(3), "a list of 3 numbers"),
    "vec6": (_vector(6), "a list of 6 numbers"),
    "table": (lambda v: isinstance(v, dict), "a table"),
    "ints": (lambda v: isinstance(v, list) and all(isinstance(e, int) for e in v), "a list of integers"),
}


@dataclass(frozen=True)
class Key:
    """One key of a profile table: its kind, a default (None = required) and a value check."""

    kind: str
    default: Any = None
    check: Callable[[Any], str | None] | None = None
    required: bool = False


def positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


def probability(v: float) -> str | None:
    return None if 0 <= v <= 1 else "must be between 0 and 1"


def one_of(*choices: str) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


def validate_table(data: Any, schema: dict[str, Key], where: str) -> dict[str, Any]:
    """Check a table against `schema`; return it with defaults filled in."""
    if not isinstance(data, dict):
        raise ProfileError(f"{where}: must be a table")
    for key in data:
        if key not in schema:
            raise ProfileError(f"{where}.{key}: unknown key")
    out: dict[str, Any] = {}
    for key, spec in schema.items():
        name = f"{where}.{key}"
        # An optional key without a default is stored as null in a run's manifest (TOML has none).
        if key not in data or (data[key] is None and spec.default is None and not spec.required):
            if spec.required:
                raise ProfileError(f"{name}: missing")
            out[key] = spec.default
            continue
        value = data[key]
        if value is None and spec.default is None and not spec.required:
            out[key] = None  # "not set", as a manifest stores it (TOML itself has no null)
            continue
        ok, what = _KINDS[spec.kind]
        if not ok(value):
            raise ProfileError(f"{name}: must be {what}, got {value!r}")
        if spec.kind == "float":
            value = float(value)
        if spec.check is not None:
            problem = spec.check(value)
            if problem:
                raise ProfileError(f"{name}: {problem}")
        out[key] = value
    return out


# --- the sections the runner uses ---------------------------------------------------------

_TOP = {
    "name": Key("str", required=True),
    "description": Key("str", ""),
    "outcome_model": Key("str", "surrogate", one_of(*OUTCOME_MODELS)),
    "devices": Key("table", {}),
    "arm": Key("table", {}),
    "safety": Key("table", required=True),
    "regulators": Key("table", required=True),
    "strip": Key("table", required=True),
    "timing": Key("table", {}),
    "runner": Key("table", {}),
    "surrogate": Key("table", {}),
    "faults": Key("table", {}),
    "camera": Key("table", {}),
    "tag": Key("table", {}),
    "hand": Key("table", {}),
    "mechanics": Key("table", {}),
    "judge": Key("table", {}),
    # Written by `flexflip calibrate-model` (run, date, log-likelihood, intervals); kept as given.
    "calibration": Key("table", {}),
}

_DEVICES = {kind: Key("str", "mock", one_of(*choices)) for kind, choices in DEVICE_CHOICES.items()}

def _arm_key(name: str) -> Key:
    """A key the real arm uses: its default and bounds are hw_config's (one set, one wording)."""
    gt, le = ARM_BOUNDS[name]
    return Key("float", ARM_DEFAULTS[name], lambda v: bound_problem(v, gt=gt, le=le))


_ARM = {
    "host": Key("str", "127.0.0.1", lambda v: None if v else "must be a non-empty string"),
    "connect_timeout_s": _arm_key("connect_timeout_s"),
    "speed_mm_s": _arm_key("speed_mm_s"),
    "accel_mm_s2": _arm_key("accel_mm_s2"),
    "approach_speed_mm_s": _arm_key("approach_speed_mm_s"),
    "tcp_offset": Key("vec6", list(ARM_DEFAULTS["tcp_offset"])),
    "observe_pose": Key("vec6", required=True),
    "pre_approach_mm": Key("float", 30.0, non_negative),
    "lift_mm": Key("float", 5.0, positive),
    "rtde_frequency_hz": _arm_key("rtde_frequency_hz"),
    "payload_kg": _arm_key("payload_kg"),
    "payload_cog_m": Key("vec3", None),
}

_SAFETY = {
    "workspace_min_mm": Key("vec3", required=True),
    "workspace_max_mm": Key("vec3", required=True),
    "table_z_mm": Key("float", SAFETY_DEFAULTS["table_z_mm"]),
    "min_tcp_height_mm": Key("float", required=True, check=non_negative),
    "max_speed_mm_s": Key("float", 500.0, positive),
}

_REGULATORS = {
    "p1_mpa": Key("float", 0.15, non_negative),
    "p2_mpa": Key("float", 0.30, non_negative),
    "max_mpa": Key("float", required=True, check=positive),
    "range_mpa": Key("vec2", [0.001, 0.5]),
    "readback_tolerance_mpa": Key("float", 0.01, positive),
    # backend settings, validated by backends/hw_config.py
    "serial": Key("table", {}),
    "ur_analog": Key("table", {}),
}

_STRIP = {
    "length_mm": Key("float", 295.0, positive),
    "width_mm": Key("float", 50.0, positive),
    "gsm": Key("float", 80.0, positive),
    "nominal_origin_mm": Key("vec3", required=True),
    "nominal_yaw_deg": Key("float", 0.0),
    "max_offset_mm": Key("float", 40.0, positive),
}

_TIMING = {
    "localize_s": Key("float", 0.5, non_negative),
    "move_overhead_s": Key("float", 0.3, non_negative),
    "fix_s": Key("float", 0.5, non_negative),
    "flex_s": Key("float", 1.0, non_negative),
    "judge_s": Key("float", 1.0, non_negative),
    "reset_s": Key("float", 0.8, non_negative),
}

_RUNNER = {
    "relocalize_every": Key("int", 1, positive),
    "max_retries": Key("int", 2, non_negative),
    "max_consecutive_faults": Key("int", 5, positive),
    "on_consecutive_faults": Key("str", "abort", one_of("abort", "pause")),
    "journal_sync": Key("str", "auto", one_of("auto", "full", "normal")),
    # A shell command run for pause, alarm, stop, abort and finish, the event as JSON on stdin
    # (events.py); "" runs nothing. `--notify` overrides it for one sweep.
    "on_event": Key("str", ""),
    "on_event_timeout_s": Key("float", 10.0, positive),
    # Shared runs: a claimed trial returns to the queue when its lease is not renewed for this
    # long (wall seconds); 0 = a few times the trial time (see stores.postgres.lease_seconds).
    "lease_s": Key("float", 0.0, non_negative),
}

# The surrogate's defaults live on the dataclass (calibrated to the paper, not physics).
_SURROGATE_CHECKS = {
    "peak_success": probability,
    "half_width_deg": positive,
    "edge_sharpness": positive,
    "x_plateau_mm": non_negative,
    "x_falloff_mm": positive,
    "pocket_falloff_mm": positive,
    "position_noise_mm": non_negative,
    "drift_after_trials": non_negative,
    "drift_peak_success": probability,
    "drift_over_trials": non_negative,
}
_SURROGATE_INTS = {"drift_after_trials", "drift_over_trials"}
_SURROGATE = {
    f.name: Key("int" if f.name in _SURROGATE_INTS else "float", f.default, _SURROGATE_CHECKS.get(f.name))
    for f in fields(SurrogateOutcome)
}

_FAULTS = {
    "serial_timeout": Key("float", 0.0, probability),
    "serial_disconnect": Key("float", 0.0, probability),
    "rtde_drop": Key("float", 0.0, probability),
    "protective_stop": Key("float", 0.0, probability),
    "dropped_frame": Key("float", 0.0, probability),
    "tag_lost": Key("float", 0.0, probability),
}


@dataclass(frozen=True)
class PressureLimits:
    """The pressures a sweep commands and the ceiling nothing may exceed (MPa)."""

    p1_mpa: float
    p2_mpa: float
    ceiling_mpa: float
    floor_mpa: float

    def check(self, p_mpa: float, what: str = "pressure") -> None:
        if not (0.0 <= p_mpa <= self.ceiling_mpa) or not math.isfinite(p_mpa):
            raise SafetyError(f"{what} {p_mpa:g} MPa is outside 0..{self.ceiling_mpa:g} MPa")


@dataclass(frozen=True)
class Profile:
    """A validated hardware profile. `data` is the profile as loaded, defaults filled in."""

    name: str
    data: dict[str, Any]
    source: str = "<memory>"
    dry_run: bool = False

    def section(self, name: str) -> dict[str, Any]:
        return self.data[name]

    @property
    def devices(self) -> dict[str, str]:
        """The backend of each device kind; all mocks in a dry run."""
        if self.dry_run:
            return {kind: "mock" for kind in DEVICE_CHOICES}
        return self.data["devices"]

    @property
    def outcome_model(self) -> str:
        return self.data["outcome_model"]

    @property
    def pressures(self) -> PressureLimits:
        r = self.data["regulators"]
        return PressureLimits(r["p1_mpa"], r["p2_mpa"], min(r["max_mpa"], r["range_mpa"][1]), r["range_mpa"][0])

    @property
    def is_mock(self) -> bool:
        return all(v == "mock" for v in self.devices.values())

    def as_dry_run(self) -> Profile:
        """The same geometry, limits and timing, with every device swapped for its mock."""
        return replace(self, dry_run=True)

    def nominal_strip(self) -> Pose:
        """T_base_S where the profile expects the strip to lie."""
        s = self.data["strip"]
        return Pose(tuple(s["nominal_origin_mm"]), (0.0, 0.0, math.radians(s["nominal_yaw_deg"])))

    def observe_pose(self) -> Pose:
        return Pose.from_ur(self.data["arm"]["observe_pose"])

    def target_poses(self, base_strip: Pose, x_mm: float, z_mm: float, theta_deg: float) -> tuple[Pose, Pose]:
        """(pre-approach, target) TCP poses in the base frame for one configuration."""
        # The pre-approach pose is the target lifted along the strip's Z.
        return hand_targets(base_strip, x_mm, z_mm, theta_deg, self.data["arm"]["pre_approach_mm"])

    def pose_violations(self, pose: Pose, what: str = "pose") -> list[str]:
        """Every way `pose` breaks the workspace box or the minimum TCP height; [] if none."""
        s = self.data["safety"]
        problems = pose_limit_problems(pose.t_mm, s["workspace_min_mm"], s["workspace_max_mm"],
                                       s["table_z_mm"], s["min_tcp_height_mm"])
        return [f"{what}: {p}" for p in problems]


def parse_profile(raw: dict[str, Any], source: str = "<memory>") -> Profile:
    """Validate a profile mapping (as read from TOML)."""
    top = validate_table(raw, _TOP, "profile")
    data: dict[str, Any] = {
        "name": top["name"],
        "description": top["description"],
        "outcome_model": top["outcome_model"],
        "devices": validate_table(top["devices"], _DEVICES, "devices"),
        "arm": validate_table(top["arm"], _ARM, "arm"),
        "safety": validate_table(top["safety"], _SAFETY, "safety"),
        "regulators": validate_table(top["regulators"], _REGULATORS, "regulators"),
        "strip": validate_table(top["strip"], _STRIP, "strip"),
        "timing": validate_table(top["timing"], _TIMING, "timing"),
        "runner": validate_table(top["runner"], _RUNNER, "runner"),
        "surrogate": validate_table(top["surrogate"], _SURROGATE, "surrogate"),
        "faults": validate_table(top["faults"], _FAULTS, "faults"),
    }
    for name in ("camera", "tag", "hand", "mechanics", "judge"):
        data[name] = dict(top[name])
    if top["calibration"]:
        data["calibration"] = dict(top["calibration"])
    _check_consistency(data)
    prof = Profile(name=data["name"], data=data, source=source)
    # Device tables are owned by their modules; validate them now so a bad key fails at load.
    from flexflip_cli.backends.real import validate_device_tables

    validate_device_tables(prof)
    if prof.outcome_model == "mechanics" or data["hand"] or data["mechanics"]:
        mechanics_config(prof)
    return prof


def mechanics_config(prof: Profile):
    """The mechanics simulator's configuration from [hand], [mechanics], [strip], [regulators]."""
    from flexflip_cli.mechanics.config import MechanicsConfig

    s, r = prof.section("strip"), prof.section("regulators")
    strip = {k: s[k] for k in ("length_mm", "width_mm", "gsm")}
    return MechanicsConfig.from_mapping(prof.section("hand"), prof.section("mechanics"), strip, r["p1_mpa"], r["p2_mpa"])


def _check_consistency(data: dict[str, Any]) -> None:
    s, r = data["safety"], data["regulators"]
    problem = safety_limits_problem(s["workspace_min_mm"], s["workspace_max_mm"], s["table_z_mm"], s["min_tcp_height_mm"])
    if problem:
        raise ProfileError(problem)
    lo, hi = r["range_mpa"]
    if not 0 <= lo < hi:
        raise ProfileError(f"regulators.range_mpa: must be [min, max] with 0 <= min < max, got {r['range_mpa']}")
    for key in ("p1_mpa", "p2_mpa"):
        if r[key] > hi:
            raise ProfileError(f"regulators.{key}: {r[key]:g} MPa is above the regulator's range ({hi:g} MPa)")
        if r[key] > r["max_mpa"]:
            raise ProfileError(f"regulators.{key}: {r[key]:g} MPa is above regulators.max_mpa ({r['max_mpa']:g})")
    if r["max_mpa"] > hi:
        raise ProfileError(f"regulators.max_mpa: {r['max_mpa']:g} MPa is above the regulator's range ({hi:g} MPa)")
    if data["arm"]["approach_speed_mm_s"] > s["max_speed_mm_s"] or data["arm"]["speed_mm_s"] > s["max_speed_mm_s"]:
        raise ProfileError(f"arm.speed_mm_s: above safety.max_speed_mm_s ({s['max_speed_mm_s']:g})")


def load_profile(path: str | Path | None = None) -> Profile:
    """Load and validate a profile file; None loads the built-in mock profile."""
    if path is None:
        text = resources.files("flexflip_cli").joinpath("profiles/mock.toml").read_text()
        source = "builtin:mock"
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise ProfileError(f"profile not found: {p}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ProfileError(f"cannot read profile {p}: {exc}") from None
        source = str(p)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{source}: malformed TOML: {exc}") from None
    return parse_profile(raw, source)


TEMPLATE = "profiles/template.toml"


def write_profile_template(out: Path, name: str = "my_rig") -> Path:
    """Write the commented profile template (a real rig's tables, each value to replace marked
    SET) to out, which must not exist; it loads as any profile, so the file is checked first."""
    import json
    import re

    from flexflip_cli.errors import InputError
    from flexflip_cli.files import atomic_outputs

    out = Path(out)
    if out.exists() or out.is_symlink():
        raise InputError(f"{out} already exists; not overwriting it")
    if not out.resolve().parent.is_dir():
        raise InputError(f"{out}: directory {out.parent} does not exist")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
        raise InputError(f"--name {name!r}: letters, digits, '.', '_' and '-' only")
    text = resources.files("flexflip_cli").joinpath(TEMPLATE).read_text()
    text = re.sub(r'^name = "my_rig"', f"name = {json.dumps(name)}", text, count=1, flags=re.M)
    parse_profile(tomllib.loads(text), str(out))  # what is written loads
    with atomic_outputs(out) as (tmp,):
        tmp.write_text(text)
    return out


def profile_from_manifest(data: dict[str, Any], source: str, dry_run: bool) -> Profile:
    """Rebuild the profile a run was started with (it is stored whole in the manifest)."""
    return replace(parse_profile(data, source), dry_run=dry_run)


@dataclass(frozen=True)
class PlanCheck:
    """The outcome of checking every planned pose against the profile's limits."""

    n_poses: int
    violations: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.violations
