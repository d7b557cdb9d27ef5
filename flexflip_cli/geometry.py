"""Rigid transforms in millimetres and the hand configuration H(x, z, θ) in the strip frame.

Poses inside flexflip are `Pose(t_mm, rotvec)`; UR's `[x, y, z, rx, ry, rz]` in metres is
produced and parsed only at the backend boundary (`to_ur`, `from_ur`).

The 4×4 matrix is the working form. A rotation vector becomes a matrix by Rodrigues' formula
here (a sweep builds poses from rotation vectors and numbers only); the other way, rotation
vector from matrix, is scipy's, imported when first asked for (UR commands, printing).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]


def rotvec_matrix(rotvec: Vec3) -> np.ndarray:
    """The 3×3 rotation matrix of a rotation vector (rad): Rodrigues' formula."""
    rx, ry, rz = rotvec
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    k = np.array(((0.0, -rz, ry), (rz, 0.0, -rx), (-ry, rx, 0.0)))
    if angle < 1e-8:
        # sin a / a and (1 − cos a) / a² to second order: exact in doubles this close to 0.
        return np.eye(3) + k + 0.5 * (k @ k)
    return np.eye(3) + (math.sin(angle) / angle) * k + ((1.0 - math.cos(angle)) / angle**2) * (k @ k)


class Pose:
    """A rigid transform: translation `t_mm` (mm) and rotation vector `rotvec` (rad).

    Immutable. The 4×4 matrix is the working form (composition is one matmul); the rotation
    vector is computed from it only when asked for.
    """

    __slots__ = ("_m", "_t", "_rotvec")

    def __init__(self, t_mm: Vec3 | list[float] = (0.0, 0.0, 0.0), rotvec: Vec3 | list[float] = (0.0, 0.0, 0.0)) -> None:
        m = np.eye(4)
        rv = tuple(float(v) for v in rotvec)
        if any(rv):
            m[:3, :3] = rotvec_matrix(rv)
        t = tuple(float(v) for v in t_mm)
        m[:3, 3] = t
        m.setflags(write=False)
        self._m = m
        self._t: Vec3 = t  # type: ignore[assignment]
        self._rotvec: Vec3 | None = rv  # type: ignore[assignment]

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        return cls._owning(np.array(m, dtype=float))

    @classmethod
    def _owning(cls, m: np.ndarray) -> Pose:
        """A pose over `m`, a 4×4 float array nobody else holds (no copy)."""
        pose = cls.__new__(cls)
        m.setflags(write=False)
        pose._m = m
        pose._t = tuple(m[:3, 3].tolist())  # type: ignore[assignment]
        pose._rotvec = None
        return pose

    @classmethod
    def from_ur(cls, pose: list[float] | tuple[float, ...]) -> Pose:
        """Parse UR's [x, y, z, rx, ry, rz] (m, rad)."""
        if len(pose) != 6:
            raise ValueError(f"a UR pose has 6 numbers, got {len(pose)}")
        return cls(tuple(float(v) * 1000.0 for v in pose[:3]), tuple(float(v) for v in pose[3:]))

    @property
    def t_mm(self) -> Vec3:
        return self._t

    @property
    def rotvec(self) -> Vec3:
        if self._rotvec is None:
            from scipy.spatial.transform import Rotation

            rv = Rotation.from_matrix(self._m[:3, :3]).as_rotvec()
            self._rotvec = (float(rv[0]), float(rv[1]), float(rv[2]))
        return self._rotvec

    def to_ur(self) -> list[float]:
        """UR's [x, y, z, rx, ry, rz] (m, rad)."""
        return [v / 1000.0 for v in self.t_mm] + list(self.rotvec)

    @property
    def rotation(self) -> Any:
        """The orientation as a scipy `Rotation`."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self._m[:3, :3])

    def matrix(self) -> np.ndarray:
        return self._m.copy()

    def apply(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Transform a point (mm) from this pose's frame to its parent's."""
        return self._m[:3, :3] @ np.asarray(v, float) + self._m[:3, 3]

    def axis(self, i: int) -> np.ndarray:
        """This frame's axis i (0, 1, 2 for x, y, z) as a unit vector in the parent frame."""
        return self._m[:3, i]

    def rotate(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Rotate a direction from this pose's frame to its parent's."""
        return self._m[:3, :3] @ np.asarray(v, float)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose._owning(self._m @ other._m)

    def inverse(self) -> Pose:
        r = self._m[:3, :3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self._m[:3, 3]
        return Pose._owning(m)

    def offset(self, dx_mm: float = 0.0, dy_mm: float = 0.0, dz_mm: float = 0.0) -> Pose:
        """The same orientation, translated in the parent frame."""
        m = self._m.copy()
        m[0, 3] += dx_mm
        m[1, 3] += dy_mm
        m[2, 3] += dz_mm
        pose = Pose._owning(m)
        pose._rotvec = self._rotvec
        return pose

    def distance_mm(self, other: Pose) -> float:
        return math.dist(self._t, other._t)

    def angle_to_deg(self, other: Pose) -> float:
        """The rotation angle between two orientations (deg)."""
        c = (np.trace(self._m[:3, :3].T @ other._m[:3, :3]) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Pose) and bool(np.array_equal(self._m, other._m))

    def __hash__(self) -> int:
        return hash(self._m.tobytes())

    def __repr__(self) -> str:
        t = ", ".join(f"{v:.3f}" for v in self.t_mm)
        r = ", ".join(f"{v:.5f}" for v in self.rotvec)
        return f"Pose(t_mm=({t}), rotvec=({r}))"


def hand_in_strip(x_mm: float, z_mm: float, theta_deg: float) -> Pose:
    """T_S_H: the hand reference point at (x, 0, z) in S, wrist turned θ about S's Y axis.

    θ = 0 is the palm facing straight down (the tool z axis along −Z of S: a half turn about
    X); positive θ raises finger #2, the finger on the tip side (−X of S): a right-handed turn
    about +Y takes −X towards +Z. The matrix is R_y(θ) · R_x(180°), written out.
    """
    th = math.radians(theta_deg)
    c, s = math.cos(th), math.sin(th)
    return Pose._owning(np.array((
        (c, 0.0, -s, float(x_mm)),
        (0.0, -1.0, 0.0, 0.0),
        (-s, 0.0, -c, float(z_mm)),
        (0.0, 0.0, 0.0, 1.0),
    )))  # fmt: skip
