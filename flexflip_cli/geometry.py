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

    Immutable. The 4×4 matrix is the working form (composition is one matmul); it is built when
    first needed, so a pose that is only moved to and checked against the limits (what a sweep
    does with most of its poses) costs no numpy. The rotation vector is computed from the matrix
    only when asked for.
    """

    # _m: the 4×4 matrix, or None until needed; _r: the rotation as 9 floats (row-major), or
    # None; _rotvec: the rotation vector, or None. At least one of them holds the rotation.
    __slots__ = ("_m", "_t", "_rotvec", "_r")

    def __init__(self, t_mm: Vec3 | list[float] = (0.0, 0.0, 0.0), rotvec: Vec3 | list[float] = (0.0, 0.0, 0.0)) -> None:
        t = tuple(float(v) for v in t_mm)
        rv = tuple(float(v) for v in rotvec)
        if len(t) != 3 or len(rv) != 3:
            raise ValueError(f"a pose needs 3 translations and 3 rotation-vector components, got {len(t)} and {len(rv)}")
        self._m = None
        self._t: Vec3 = t  # type: ignore[assignment]
        self._rotvec: Vec3 | None = rv  # type: ignore[assignment]
        self._r: tuple[float, ...] | None = None if any(rv) else _IDENTITY_ROWS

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
        pose._r = None
        return pose

    @classmethod
    def _from_rows(cls, rows: tuple[float, ...], t_mm: Vec3, rotvec: Vec3 | None = None) -> Pose:
        """A pose from its rotation as 9 floats (row-major) and its translation (no numpy)."""
        pose = cls.__new__(cls)
        pose._m = None
        pose._t = t_mm
        pose._rotvec = rotvec
        pose._r = rows
        return pose

    def _matrix(self) -> np.ndarray:
        """The 4×4 matrix (read-only, shared), built on first use."""
        m = self._m
        if m is None:
            m = np.eye(4)
            if self._r is not None:
                if self._r is not _IDENTITY_ROWS:
                    m[:3, :3] = np.array(self._r).reshape(3, 3)
            elif any(self._rotvec):  # type: ignore[arg-type]
                m[:3, :3] = rotvec_matrix(self._rotvec)  # type: ignore[arg-type]
            m[:3, 3] = self._t
            m.setflags(write=False)
            self._m = m
        return m

    def rows(self) -> tuple[float, ...]:
        """The rotation matrix as 9 floats, row by row."""
        r = self._r
        if r is None:
            r = self._r = tuple(self._matrix()[:3, :3].ravel().tolist())
        return r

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

            rv = Rotation.from_matrix(self._matrix()[:3, :3]).as_rotvec()
            self._rotvec = (float(rv[0]), float(rv[1]), float(rv[2]))
        return self._rotvec

    def to_ur(self) -> list[float]:
        """UR's [x, y, z, rx, ry, rz] (m, rad)."""
        return [v / 1000.0 for v in self.t_mm] + list(self.rotvec)

    @property
    def rotation(self) -> Any:
        """The orientation as a scipy `Rotation`."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self._matrix()[:3, :3])

    def matrix(self) -> np.ndarray:
        return self._matrix().copy()

    def apply(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Transform a point (mm) from this pose's frame to its parent's."""
        m = self._matrix()
        return m[:3, :3] @ np.asarray(v, float) + m[:3, 3]

    def axis(self, i: int) -> np.ndarray:
        """This frame's axis i (0, 1, 2 for x, y, z) as a unit vector in the parent frame."""
        return self._matrix()[:3, i]

    def rotate(self, v: np.ndarray | list[float]) -> np.ndarray:
        """Rotate a direction from this pose's frame to its parent's."""
        return self._matrix()[:3, :3] @ np.asarray(v, float)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose._owning(self._matrix() @ other._matrix())

    def inverse(self) -> Pose:
        r = self._matrix()[:3, :3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self._matrix()[:3, 3]
        return Pose._owning(m)

    def offset(self, dx_mm: float = 0.0, dy_mm: float = 0.0, dz_mm: float = 0.0) -> Pose:
        """The same orientation, translated in the parent frame."""
        x, y, z = self._t
        # The rotation exactly as it is: the matrix's own rows if there is a matrix.
        rows = self.rows() if self._r is None and self._m is not None else self._r
        return Pose._from_rows(rows, (x + dx_mm, y + dy_mm, z + dz_mm), self._rotvec)  # type: ignore[arg-type]

    def distance_mm(self, other: Pose) -> float:
        return math.dist(self._t, other._t)

    def angle_to_deg(self, other: Pose) -> float:
        """The rotation angle between two orientations (deg)."""
        c = (np.trace(self._matrix()[:3, :3].T @ other._matrix()[:3, :3]) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Pose) and bool(np.array_equal(self._matrix(), other._matrix()))

    def __hash__(self) -> int:
        return hash(self._matrix().tobytes())

    def __repr__(self) -> str:
        t = ", ".join(f"{v:.3f}" for v in self.t_mm)
        r = ", ".join(f"{v:.5f}" for v in self.rotvec)
        return f"Pose(t_mm=({t}), rotvec=({r}))"


_IDENTITY_ROWS = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def hand_in_strip(x_mm: float, z_mm: float, theta_deg: float) -> Pose:
    """T_S_H: the hand reference point at (x, 0, z) in S, wrist turned θ about S's Y axis.

    θ = 0 is the palm facing straight down (the tool z axis along −Z of S: a half turn about
    X); positive θ raises finger #2, the finger on the tip side (−X of S): a right-handed turn
    about +Y takes −X towards +Z. The matrix is R_y(θ) · R_x(180°), written out.
    """
    th = math.radians(theta_deg)
    c, s = math.cos(th), math.sin(th)
    return Pose._from_rows((c, 0.0, -s, 0.0, -1.0, 0.0, -s, 0.0, -c), (float(x_mm), 0.0, float(z_mm)))


def hand_targets(base_strip: Pose, x_mm: float, z_mm: float, theta_deg: float, lift_mm: float) -> tuple[Pose, Pose]:
    """(T_base_H lifted by `lift_mm` along the strip's Z, T_base_H) with T_base_H = T_base_S ·
    `hand_in_strip(x, z, θ)`: the product written out in floats (H's zeros and ±1 skipped)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = base_strip.rows()
    tx, ty, tz = base_strip.t_mm
    th = math.radians(theta_deg)
    c, s = math.cos(th), math.sin(th)
    x, z = float(x_mm), float(z_mm)
    rows = (a00 * c - a02 * s, -a01, -a00 * s - a02 * c,
            a10 * c - a12 * s, -a11, -a10 * s - a12 * c,
            a20 * c - a22 * s, -a21, -a20 * s - a22 * c)  # fmt: skip
    px, py, pz = a00 * x + a02 * z + tx, a10 * x + a12 * z + ty, a20 * x + a22 * z + tz
    lift = float(lift_mm)
    pre = Pose._from_rows(rows, (px + a02 * lift, py + a12 * lift, pz + a22 * lift))
    return pre, Pose._from_rows(rows, (px, py, pz))
