"""Where the strip is, from its AprilTag: T_base_S = T_base_tcp · T_tcp_cam · T_cam_tag · T_tag_S.

pupil-apriltags gives T_cam_tag (its tag frame: x right, y down as printed, z into the tag). Its
pixel coordinates sit half a pixel from OpenCV's (a pixel centre is at +0.5), so the principal
point it is given is (cx + 0.5, cy + 0.5) for intrinsics calibrated with OpenCV. Frames must be
undistorted first; the cameras in `vision.camera` do that.

pupil-apriltags' own corners are off by up to ~0.25 px on clean anti-aliased renders, which
near a frontal view at 0.5 m turns into 4–6° of rotation error (the tilt of a frontal square
shows only as a ~0.1 px/° difference between opposite edge lengths). So by default each edge of
the black square is re-measured to ~0.03 px from intensity profiles across it, the corners are
the intersections of the fitted edge lines, and T_cam_tag comes from OpenCV's planar-square PnP
(IPPE) on those corners. `refine=False` keeps pupil-apriltags' own pose.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexflip_cli.backends.base import StripFix
from flexflip_cli.errors import InputError, LocalizationError
from flexflip_cli.geometry import Pose
from flexflip_cli.vision.config import CameraConfig, TagConfig

# pupil-apriltags reports pixel centres at +0.5 relative to OpenCV's integer centres.
APRILTAG_PIXEL_OFFSET = 0.5

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class TagPose:
    """One detected tag: T_cam_tag (m), the strip tip in the camera frame (m), detection quality."""

    tag_id: int
    t_cam_tag_m: Vec3
    R_cam_tag: tuple[Vec3, Vec3, Vec3]
    tip_cam_m: Vec3
    decision_margin: float
    pose_error: float  # pupil-apriltags' object-space error, or IPPE's rms reprojection error (px)
    corners_px: tuple[tuple[float, float], ...]  # OpenCV pixel convention, pupil-apriltags' order

    @property
    def distance_mm(self) -> float:
        """Camera centre to tag centre (mm)."""
        return 1000.0 * float(np.linalg.norm(self.t_cam_tag_m))

    def cam_tag(self) -> Pose:
        """T_cam_tag as a Pose in mm."""
        m = np.eye(4)
        m[:3, :3] = self.R_cam_tag
        m[:3, 3] = np.asarray(self.t_cam_tag_m) * 1000.0
        return Pose.from_matrix(m)

    def as_json(self) -> dict[str, Any]:
        """The fields as plain lists and numbers."""
        d = asdict(self)
        return {k: (_lists(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _lists(v: Any) -> Any:
    return [_lists(e) for e in v] if isinstance(v, (tuple, list)) else v


def _vec(a: Any) -> Vec3:
    x, y, z = (float(e) for e in np.ravel(a))
    return (x, y, z)


def make_detector(family: str) -> Any:
    """A pupil-apriltags Detector for one family (the library allows one family per Detector)."""
    import pupil_apriltags

    class _Detector(pupil_apriltags.Detector):  # type: ignore[misc]
        def __del__(self) -> None:
            # pupil-apriltags frees the tag family and then destroys the detector, whose C
            # destructor reads the freed family (use after free: heap corruption after a few
            # dozen detectors). Unregistering the families first makes the order safe.
            if getattr(self, "tag_detector_ptr", None) is not None:
                self.libc.apriltag_detector_clear_families.restype = None
                self.libc.apriltag_detector_clear_families(self.tag_detector_ptr)
            super().__del__()

    # Decimated quad search is 3-4× faster; `refine_corners` restores the sub-pixel accuracy.
    return _Detector(families=family, quad_decimate=2.0, refine_edges=1)


def to_gray(frame: np.ndarray) -> np.ndarray:
    """A contiguous uint8 grey image from a grey or BGR frame."""
    if frame.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {frame.dtype}")
    if frame.ndim == 3:
        import cv2

        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    elif frame.ndim != 2:
        raise ValueError(f"frames must be H×W or H×W×3, got shape {frame.shape}")
    return np.ascontiguousarray(frame)


# Profiles across an edge are sampled every quarter pixel, no further than this into either side.
_PROFILE_STEP_PX = 0.25
_PROFILE_HALF_WIDTH_PX = 4.0
# A refinement that moves a corner further than this has locked onto something else.
_MAX_CORNER_SHIFT_PX = 1.5


def refine_corners(gray: np.ndarray, corners_px: np.ndarray, cells: int = 8,
                   iterations: int = 2) -> np.ndarray | None:
    """The black square's corners (px, OpenCV convention) re-measured from its four edges.

    Each edge is located along many intensity profiles across it: the integral of the profile's
    darkness from the inner end is the distance to the edge, whatever the blur. Profiles stay
    within half a cell of the edge (the black border inside, the white border outside). The
    corners are the intersections of the fitted lines. None if an edge has no contrast.
    """
    from scipy.ndimage import map_coordinates

    img = np.asarray(gray, dtype=np.float32)
    c = np.asarray(corners_px, dtype=float)
    for _ in range(iterations):
        centre = c.mean(axis=0)
        fits = []
        for i in range(4):
            a, b = c[i], c[(i + 1) % 4]
            length = float(np.linalg.norm(b - a))
            d = (b - a) / length
            n = np.array([-d[1], d[0]])
            if np.dot((a + b) / 2 - centre, n) < 0:
                n = -n  # outward
            # The border cell's width across this edge is the square's width across it / cells.
            opposite = (c[(i + 2) % 4] + c[(i + 3) % 4]) / 2 - a
            width = abs(float(np.dot(opposite, n)))
            half = min(0.45 * width / cells, _PROFILE_HALF_WIDTH_PX)
            offsets = np.arange(-half, half + 1e-9, _PROFILE_STEP_PX)
            along = np.arange(0.12, 0.88 + 1e-9, 1.0 / max(length, 1.0)) * length
            pts = a + along[:, None, None] * d + offsets[None, :, None] * n
            prof = map_coordinates(img, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1,
                                   mode="nearest").reshape(pts.shape[:2])
            k = max(2, len(offsets) // 6)
            dark, bright = float(np.median(prof[:, :k])), float(np.median(prof[:, -k:]))
            if bright - dark < 10.0:
                return None
            darkness = np.clip((bright - prof) / (bright - dark), 0.0, 1.0)
            # Trapezoid integral from the inner end of each profile.
            inner = _PROFILE_STEP_PX * (darkness.sum(axis=1) - 0.5 * (darkness[:, 0] + darkness[:, -1]))
            edge = a + along[:, None] * d + (inner - half)[:, None] * n
            mean = edge.mean(axis=0)
            direction = np.linalg.svd(edge - mean)[2][0]
            fits.append((mean, direction))
        new = []
        for i in range(4):
            (m1, d1), (m2, d2) = fits[(i - 1) % 4], fits[i]
            s1, _ = np.linalg.solve(np.column_stack([d1, -d2]), m2 - m1)
            new.append(m1 + s1 * d1)
        c = np.array(new)
    return c


def _square_pose(corners_px: np.ndarray, size_mm: float, camera: CameraConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """(R_cam_tag, t_cam_tag in m, rms reprojection error in px) from the four corners by IPPE."""
    import cv2

    h = size_mm / 2000.0
    # pupil-apriltags' corner order in its tag frame, which is also what IPPE_SQUARE expects.
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    _, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, np.asarray(corners_px, dtype=np.float64),
                                                  camera.matrix(), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    best = int(np.argmin(np.ravel(errors)))
    r, _ = cv2.Rodrigues(rvecs[best])
    return r, np.ravel(tvecs[best]), float(np.ravel(errors)[best])


def detect_tag_pose(gray: np.ndarray, tag: TagConfig, camera: CameraConfig, *,
                    detector: Any = None, refine: bool = True) -> TagPose:
    """The pose of `tag` in one undistorted frame; LocalizationError if it is absent or ambiguous."""
    detector = make_detector(tag.family) if detector is None else detector
    params = (camera.fx, camera.fy, camera.cx + APRILTAG_PIXEL_OFFSET, camera.cy + APRILTAG_PIXEL_OFFSET)
    image = to_gray(gray)
    detections = detector.detect(image, estimate_tag_pose=True, camera_params=params,
                                 tag_size=tag.size_mm / 1000.0)
    mine = [d for d in detections if d.tag_id == tag.tag_id]
    if not mine:
        others = sorted({int(d.tag_id) for d in detections})
        seen = f" (saw {tag.family} ids {', '.join(map(str, others))})" if others else ""
        raise LocalizationError(f"tag {tag.family} id {tag.tag_id} not found in the frame{seen}")
    if len(mine) > 1:
        raise LocalizationError(f"tag {tag.family} id {tag.tag_id} seen {len(mine)} times; refusing to guess")
    d = mine[0]
    if d.decision_margin < tag.min_decision_margin:
        raise LocalizationError(
            f"tag id {tag.tag_id}: decision margin {d.decision_margin:.1f} below {tag.min_decision_margin:g}"
        )
    r = np.asarray(d.pose_R, dtype=float)
    t = np.asarray(d.pose_t, dtype=float).ravel()
    error = float(d.pose_err)
    corners = np.asarray(d.corners, dtype=float) - APRILTAG_PIXEL_OFFSET
    if refine:
        refined = refine_corners(image, corners, tag.cells)
        if refined is not None and np.abs(refined - corners).max() <= _MAX_CORNER_SHIFT_PX:
            corners = refined
        r, t, error = _square_pose(corners, tag.size_mm, camera)
    tip = r @ (np.asarray(tag.tag_to_tip.t_mm) / 1000.0) + t
    return TagPose(
        tag_id=int(d.tag_id),
        t_cam_tag_m=_vec(t),
        R_cam_tag=(_vec(r[0]), _vec(r[1]), _vec(r[2])),
        tip_cam_m=_vec(tip),
        decision_margin=float(d.decision_margin),
        pose_error=error,
        corners_px=tuple((float(u), float(v)) for u, v in corners),
    )


def locate_in_image(path: Path, tag: TagConfig, camera: CameraConfig) -> TagPose:
    """The tag's pose in one raw image file, undistorted with `camera`'s intrinsics first.

    InputError for a missing, unreadable or wrongly sized image; LocalizationError if the tag
    is not in it.
    """
    import cv2

    from flexflip_cli.vision.camera import Undistorter

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image not found: {path}")
    frame = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if frame is None:
        raise InputError(f"cannot read {path} as an image")
    undistorter = Undistorter(camera)
    problem = undistorter.size_problem(frame)
    if problem:
        raise InputError(f"{path}: {problem}")
    return detect_tag_pose(undistorter(frame), tag, camera)


def tilt_deg(base_strip: Pose) -> float:
    """Angle between the strip's Z axis and the base's Z axis (the table normal), in degrees."""
    z = base_strip.rotation.apply([0.0, 0.0, 1.0])
    return math.degrees(math.acos(max(-1.0, min(1.0, float(z[2])))))


class AprilTagLocalizer:
    """`Localizer` over pupil-apriltags, with the profile's plausibility limits.

    `expected_strip` (T_base_S where the profile expects the strip) and `table_z_mm` (the table
    plane's height in the base frame) enable the offset and height checks; the base's Z axis is
    taken as the table normal.
    """

    def __init__(self, tag: TagConfig, camera: CameraConfig, *, expected_strip: Pose | None = None,
                 table_z_mm: float | None = None) -> None:
        self.tag = tag
        self.camera = camera
        self.expected_strip = expected_strip
        self.table_z_mm = table_z_mm
        self._detector = make_detector(tag.family)

    def detect(self, frame: np.ndarray) -> TagPose:
        """The tag's pose in the camera frame, no plausibility checks."""
        return detect_tag_pose(frame, self.tag, self.camera, detector=self._detector)

    def locate_tag(self, frame: np.ndarray, base_tcp: Pose) -> tuple[Pose, TagPose]:
        """T_base_tag (mm) from a frame taken with the TCP at `base_tcp`, and the detection."""
        seen = self.detect(frame)
        return base_tcp @ self.tag.hand_eye @ seen.cam_tag(), seen

    def locate(self, frame: np.ndarray, base_tcp: Pose) -> StripFix:
        """T_base_S from one frame; LocalizationError if the tag is absent or the pose implausible."""
        base_tag, seen = self.locate_tag(frame, base_tcp)
        base_strip = base_tag @ self.tag.tag_to_tip
        evidence: dict[str, Any] = {
            "tag_id": seen.tag_id,
            "decision_margin": round(seen.decision_margin, 2),
            "distance_mm": round(seen.distance_mm, 2),
            "tilt_deg": round(tilt_deg(base_strip), 3),
        }
        problems = self._problems(base_strip, seen, evidence)
        if problems:
            raise LocalizationError(f"implausible strip pose: {'; '.join(problems)}")
        return StripFix(base_strip, evidence)

    def _problems(self, base_strip: Pose, seen: TagPose, evidence: dict[str, Any]) -> list[str]:
        tag = self.tag
        out = []
        if not tag.min_distance_mm <= seen.distance_mm <= tag.max_distance_mm:
            out.append(f"tag {seen.distance_mm:.0f} mm from the camera, outside "
                       f"{tag.min_distance_mm:g}..{tag.max_distance_mm:g} mm")
        if evidence["tilt_deg"] > tag.max_tilt_deg:
            out.append(f"strip plane tilted {evidence['tilt_deg']:.1f}° from the table (limit {tag.max_tilt_deg:g}°)")
        if self.table_z_mm is not None:
            height = base_strip.t_mm[2] - self.table_z_mm
            evidence["height_mm"] = round(height, 2)
            if abs(height) > tag.max_height_mm:
                out.append(f"strip tip {height:.1f} mm from the table plane (limit {tag.max_height_mm:g} mm)")
        if self.expected_strip is not None:
            offset = base_strip.distance_mm(self.expected_strip)
            evidence["offset_mm"] = round(offset, 2)
            if offset > tag.max_offset_mm:
                out.append(f"strip tip {offset:.1f} mm from where it is expected (limit {tag.max_offset_mm:g} mm)")
        return out
