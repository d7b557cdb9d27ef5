"""The profile's `[camera]` and `[tag]` tables as frozen, validated configurations.

`from_mapping(d, where)` checks every key (unknown keys are errors, as are wrong types and
impossible values) and raises `ProfileError` naming the key: `tag.size_mm: must be > 0`.
Poses are tables `{ t_mm = [x, y, z], rotvec_deg = [rx, ry, rz] }`: a translation in mm and a
rotation vector whose length is the angle in degrees.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from flexflip_cli.errors import ProfileError
from flexflip_cli.geometry import Pose

# Black-square edge in cells (data bits + the black border) and the largest id of each family
# that both OpenCV can draw and pupil-apriltags can detect.
TAG_FAMILIES: dict[str, tuple[int, int]] = {
    "tag16h5": (6, 30),
    "tag25h9": (7, 35),
    "tag36h11": (8, 587),
}

# OpenCV's distortion models take 4, 5, 8, 12 or 14 coefficients.
_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)

_Check = Callable[[Any], str | None]
_REQUIRED = object()  # marks a key that has no default


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


class _Table:
    """Reads one profile table key by key, naming `where.key` in every error."""

    def __init__(self, d: Any, where: str, known: set[str]) -> None:
        if not isinstance(d, dict):
            raise ProfileError(f"{where}: must be a table")
        unknown = sorted(set(d) - known)
        if unknown:
            raise ProfileError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        self.d, self.where = d, where

    def name(self, key: str) -> str:
        return f"{self.where}.{key}"

    def _get(self, key: str, default: Any) -> Any:
        if key in self.d:
            return self.d[key]
        if default is _REQUIRED:
            raise ProfileError(f"{self.name(key)}: missing")
        return default

    def number(self, key: str, default: Any = _REQUIRED, check: _Check | None = None) -> float:
        v = self._get(key, default)
        if not _is_number(v):
            raise ProfileError(f"{self.name(key)}: must be a number, got {v!r}")
        return self._checked(key, float(v), check)

    def integer(self, key: str, default: Any = _REQUIRED, check: _Check | None = None) -> int:
        v = self._get(key, default)
        if not _is_int(v):
            raise ProfileError(f"{self.name(key)}: must be an integer, got {v!r}")
        return self._checked(key, v, check)

    def numbers(self, key: str, default: Any, lengths: tuple[int, ...]) -> tuple[float, ...]:
        v = self._get(key, default)
        if not isinstance(v, (list, tuple)) or not all(_is_number(e) for e in v):
            raise ProfileError(f"{self.name(key)}: must be a list of numbers, got {v!r}")
        if len(v) not in lengths:
            counts = " or ".join(str(n) for n in lengths)
            raise ProfileError(f"{self.name(key)}: must have {counts} numbers, got {len(v)}")
        return tuple(float(e) for e in v)

    def pose(self, key: str, default: Any = _REQUIRED) -> Pose:
        v = self._get(key, default)
        if isinstance(v, Pose):
            return v
        table = _Table(v, self.name(key), {"t_mm", "rotvec_deg"})
        t = table.numbers("t_mm", (0.0, 0.0, 0.0), (3,))
        rv = np.radians(table.numbers("rotvec_deg", (0.0, 0.0, 0.0), (3,)))
        return Pose(t, tuple(float(e) for e in rv))

    def _checked(self, key: str, v: Any, check: _Check | None) -> Any:
        problem = check(v) if check is not None else None
        if problem:
            raise ProfileError(f"{self.name(key)}: {problem}")
        return v



@dataclass(frozen=True)
class CameraConfig:
    """A camera: where to open it, its resolution (px), pinhole intrinsics (px) and distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 1280
    height: int = 720
    device: int | str = 0
    dist: tuple[float, ...] = ()
    timeout_s: float = 2.0
    # Webcams queue stale frames; after the arm moves, these many are discarded before a grab.
    drop_frames: int = 2

    @classmethod
    def from_mapping(cls, d: dict[str, Any], where: str = "camera") -> CameraConfig:
        """Validate a `[camera]` table."""
        t = _Table(d, where, {"device", "width", "height", "fx", "fy", "cx", "cy", "dist",
                              "timeout_s", "drop_frames"})
        device = t._get("device", 0)
        if not (_is_int(device) and device >= 0) and not (isinstance(device, str) and device):
            raise ProfileError(f"{t.name('device')}: must be a device index >= 0 or a path, got {device!r}")
        width = t.integer("width", 1280, _positive)
        height = t.integer("height", 720, _positive)
        cx = t.number("cx", _REQUIRED, lambda v: None if 0 <= v <= width else f"must be within 0..width ({width})")
        cy = t.number("cy", _REQUIRED, lambda v: None if 0 <= v <= height else f"must be within 0..height ({height})")
        return cls(
            fx=t.number("fx", _REQUIRED, _positive),
            fy=t.number("fy", _REQUIRED, _positive),
            cx=cx,
            cy=cy,
            width=width,
            height=height,
            device=device,
            dist=t.numbers("dist", [], _DIST_LENGTHS),
            timeout_s=t.number("timeout_s", 2.0, _positive),
            drop_frames=t.integer("drop_frames", 2, _non_negative),
        )

    def matrix(self) -> np.ndarray:
        """The 3×3 camera matrix K (px)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """Whether frames need undistorting (any non-zero coefficient)."""
        return any(c != 0.0 for c in self.dist)


@dataclass(frozen=True)
class TagConfig:
    """The strip's AprilTag, where the strip's tip is relative to it, and what counts as plausible.

    `tag_to_tip` is T_tag_S (the strip frame in the tag frame, mm); `hand_eye` is T_tcp_cam
    (the camera frame in the TCP frame, mm). The tag frame is pupil-apriltags': x right, y down
    (as printed), z into the tag.
    """

    tag_id: int
    size_mm: float
    tag_to_tip: Pose
    hand_eye: Pose
    family: str = "tag36h11"
    max_tilt_deg: float = 10.0
    max_offset_mm: float = 40.0
    max_height_mm: float = 10.0
    min_distance_mm: float = 100.0
    max_distance_mm: float = 800.0
    min_decision_margin: float = 20.0

    @classmethod
    def from_mapping(cls, d: dict[str, Any], where: str = "tag") -> TagConfig:
        """Validate a `[tag]` table."""
        t = _Table(d, where, {"family", "id", "size_mm", "tag_to_tip", "hand_eye", "max_tilt_deg",
                              "max_offset_mm", "max_height_mm", "distance_range_mm",
                              "min_decision_margin"})
        family = t._get("family", "tag36h11")
        if family not in TAG_FAMILIES:
            raise ProfileError(f"{t.name('family')}: must be one of {', '.join(TAG_FAMILIES)}, got {family!r}")
        n_ids = TAG_FAMILIES[family][1]
        tag_id = t.integer("id", _REQUIRED, lambda v: None if 0 <= v < n_ids else f"must be within 0..{n_ids - 1} for {family}")
        lo, hi = t.numbers("distance_range_mm", [100.0, 800.0], (2,))
        if not 0 <= lo < hi:
            raise ProfileError(f"{t.name('distance_range_mm')}: must be [min, max] with 0 <= min < max, got {[lo, hi]}")
        return cls(
            tag_id=tag_id,
            size_mm=t.number("size_mm", _REQUIRED, _positive),
            tag_to_tip=t.pose("tag_to_tip", _REQUIRED),
            hand_eye=t.pose("hand_eye", _REQUIRED),
            family=family,
            max_tilt_deg=t.number("max_tilt_deg", 10.0, lambda v: None if 0 < v <= 90 else "must be within (0, 90]"),
            max_offset_mm=t.number("max_offset_mm", 40.0, _positive),
            max_height_mm=t.number("max_height_mm", 10.0, _positive),
            min_distance_mm=lo,
            max_distance_mm=hi,
            min_decision_margin=t.number("min_decision_margin", 20.0, _non_negative),
        )

    @property
    def cells(self) -> int:
        """Cells across the black square (data bits plus the black border)."""
        return TAG_FAMILIES[self.family][0]


def load_vision_tables(path: Path) -> tuple[CameraConfig, TagConfig]:
    """The `[camera]` and `[tag]` tables of a profile file, validated; ProfileError if not."""
    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ProfileError(f"profile not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"cannot read profile {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: malformed TOML: {exc}") from None
    for name in ("camera", "tag"):
        if name not in raw:
            raise ProfileError(f"{name}: missing (the profile has no [{name}] table)")
    return CameraConfig.from_mapping(raw["camera"], "camera"), TagConfig.from_mapping(raw["tag"], "tag")
