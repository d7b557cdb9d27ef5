"""Rigid transforms in millimetres and the hand configuration H(x, z, θ) in the strip frame.

Poses inside flexflip are `Pose(t_mm, rotvec)`; UR's `[x, y, z, rx, ry, rz]` in metres is
produced and parsed only at the backend boundary (`to_ur`, `from_ur`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

Vec3 = tuple[float, float, float]


class Pose:
    """A rigid transform: translation `t_mm` (mm) and rotation vector `rotvec` (rad).

    Immutable. The 4×4 matrix is the working form (composition is one matmul); the rotation
    vector is computed from it only when asked for, since scipy's per-call overhead would
    otherwise dominate a mock sweep.
    """

    __slots__ = ("_m", "_rotvec")

    def __init__(self, t_mm: Vec3 | list[float] = (0.0, 0.0, 0.0), rotvec: Vec3 | list[float] = (0.0, 0.0, 0.0)) -> None:
        m = np.eye(4)
        rv = tuple(float(v) for v in rotvec)
        if any(rv):
            m[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
        m[:3, 3] = [float(v) for v in t_mm]
        m.setflags(write=False)
        self._m = m
        self._rotvec: Vec3 | None = rv

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        pose = cls.__new__(cls)
        m = np.array(m, dtype=float)
        m.setflags(write=False)
        pose._m = m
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
        return (float(self._m[0, 3]), float(self._m[1, 3]), float(self._m[2, 3]))

    @property
    def rotvec(self) -> Vec3:
        if self._rotvec is None:
            rv = Rotation.from_matrix(self._m[:3, :3]).as_rotvec()
            self._rotvec = (float(rv[0]), float(rv[1]), float(rv[2]))
        return self._rotvec

    def to_ur(self) -> list[float]:
        """UR's [x, y, z, rx, ry, rz] (m, rad)."""
        return [v / 1000.0 for v in self.t_mm] + list(self.rotvec)

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_matrix(self._m[:3, :3])

    def matrix(self) -> np.ndarray:
        return self._m.copy()

    def apply(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Transform a point (mm) from this pose's frame to its parent's."""
        return self._m[:3, :3] @ np.asarray(v, float) + self._m[:3, 3]

    def rotate(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Rotate a direction from this pose's frame to its parent's."""
        return self._m[:3, :3] @ np.asarray(v, float)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose.from_matrix(self._m @ other._m)

    def inverse(self) -> Pose:
        r = self._m[:3, :3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self._m[:3, 3]
        return Pose.from_matrix(m)

    def offset(self, dx_mm: float = 0.0, dy_mm: float = 0.0, dz_mm: float = 0.0) -> Pose:
        """The same orientation, translated in the parent frame."""
        m = self._m.copy()
        m[:3, 3] += (dx_mm, dy_mm, dz_mm)
        return Pose.from_matrix(m)

    def distance_mm(self, other: Pose) -> float:
        d = self._m[:3, 3] - other._m[:3, 3]
        return float(np.sqrt(d @ d))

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


# θ = 0 is the palm facing straight down: the tool z axis points along −Z of the strip frame.
_PALM_DOWN = Rotation.from_euler("x", 180.0, degrees=True)


@lru_cache(maxsize=65536)
def hand_in_strip(x_mm: float, z_mm: float, theta_deg: float) -> Pose:
    """T_S_H: the hand reference point at (x, 0, z) in S, wrist turned θ about S's Y axis.

    Positive θ raises finger #2, the finger on the tip side (−X of S): a right-handed turn
    about +Y takes −X towards +Z.
    """
    rot = Rotation.from_euler("y", theta_deg, degrees=True) * _PALM_DOWN
    return Pose((float(x_mm), 0.0, float(z_mm)), tuple(float(v) for v in rot.as_rotvec()))
