"""Rigid transforms in millimetres and the hand configuration H(x, z, θ) in the strip frame.

Poses inside flexflip are `Pose(t_mm, rotvec)`; UR's `[x, y, z, rx, ry, rz]` in metres is
produced and parsed only at the backend boundary (`to_ur`, `from_ur`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Pose:
    """A rigid transform: translation in mm and a rotation vector in radians."""

    t_mm: Vec3 = (0.0, 0.0, 0.0)
    rotvec: Vec3 = (0.0, 0.0, 0.0)

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        m = np.asarray(m, dtype=float)
        rv = Rotation.from_matrix(m[:3, :3]).as_rotvec()
        return cls(tuple(float(v) for v in m[:3, 3]), tuple(float(v) for v in rv))

    @classmethod
    def from_ur(cls, pose: list[float] | tuple[float, ...]) -> Pose:
        """Parse UR's [x, y, z, rx, ry, rz] (m, rad)."""
        if len(pose) != 6:
            raise ValueError(f"a UR pose has 6 numbers, got {len(pose)}")
        return cls(tuple(float(v) * 1000.0 for v in pose[:3]), tuple(float(v) for v in pose[3:]))

    def to_ur(self) -> list[float]:
        """UR's [x, y, z, rx, ry, rz] (m, rad)."""
        return [v / 1000.0 for v in self.t_mm] + list(self.rotvec)

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_rotvec(self.rotvec)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation.as_matrix()
        m[:3, 3] = self.t_mm
        return m

    def __matmul__(self, other: Pose) -> Pose:
        return Pose.from_matrix(self.matrix() @ other.matrix())

    def inverse(self) -> Pose:
        return Pose.from_matrix(np.linalg.inv(self.matrix()))

    def offset(self, dx_mm: float = 0.0, dy_mm: float = 0.0, dz_mm: float = 0.0) -> Pose:
        """The same orientation, translated in the parent frame."""
        t = self.t_mm
        return Pose((t[0] + dx_mm, t[1] + dy_mm, t[2] + dz_mm), self.rotvec)

    def distance_mm(self, other: Pose) -> float:
        return float(np.linalg.norm(np.subtract(self.t_mm, other.t_mm)))


# θ = 0 is the palm facing straight down: the tool z axis points along −Z of the strip frame.
_PALM_DOWN = Rotation.from_euler("x", 180.0, degrees=True)


def hand_in_strip(x_mm: float, z_mm: float, theta_deg: float) -> Pose:
    """T_S_H: the hand reference point at (x, 0, z) in S, wrist turned θ about S's Y axis.

    Positive θ raises finger #2, the finger on the tip side (−X of S): a right-handed turn
    about +Y takes −X towards +Z.
    """
    rot = Rotation.from_euler("y", theta_deg, degrees=True) * _PALM_DOWN
    return Pose((float(x_mm), 0.0, float(z_mm)), tuple(float(v) for v in rot.as_rotvec()))
