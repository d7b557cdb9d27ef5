"""AprilTag localization against tags rendered at known camera poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexflip_cli.errors import HardwareError, LocalizationError
from flexflip_cli.geometry import Pose
from flexflip_cli.vision.config import CameraConfig, TagConfig
from flexflip_cli.vision.localize import (
    AprilTagLocalizer,
    detect_tag_pose,
    make_detector,
    tilt_deg,
)
from vision_render import C525_720P, cam_tag_in_scene, look_at, pose_error, render, render_tag, tag_texture

FX, FY, CX, CY, W, H = C525_720P
CAMERA = CameraConfig(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
# Printed face up, x along the strip into its body, centre 25 mm from the tip (see the example profile).
TAG_TO_TIP = Pose((-25.0, 0.0, 0.0), (math.pi, 0.0, 0.0))
HAND_EYE = Pose((0.0, 45.0, -15.0), (0.0, 0.0, 0.0))
TAG = TagConfig(tag_id=7, size_mm=32.0, tag_to_tip=TAG_TO_TIP, hand_eye=HAND_EYE)


@pytest.fixture(scope="module")
def detector():
    return make_detector("tag36h11")


POSES = [
    look_at(200.0),
    look_at(250.0, 35.0, 0.0, 20.0, (20.0, -10.0)),
    look_at(300.0, 50.0, 120.0, 100.0, (30.0, 30.0)),
    look_at(350.0, 20.0, 200.0, 180.0, (-60.0, 20.0)),
    look_at(400.0, 3.0, 30.0, -135.0),
    look_at(450.0, 5.0, 0.0, 0.0),
    look_at(500.0, 40.0, 60.0, -70.0, (-50.0, 30.0)),
    look_at(500.0, 0.0, 0.0, 90.0, (80.0, -60.0)),
]


@pytest.mark.parametrize("truth", POSES, ids=lambda p: f"z{p.t_mm[2]:.0f}")
def test_recovers_pose_within_2_mm_and_1_degree(truth, detector):
    img = render_tag(7, 32.0, truth, noise_sigma=2.0, seed=1)
    seen = detect_tag_pose(img, TAG, CAMERA, detector=detector)
    t_err, r_err = pose_error(seen.cam_tag(), truth)
    assert seen.tag_id == 7
    assert t_err <= 2.0 and r_err <= 1.0, (t_err, r_err)
    # Near head-on with noise the tilt is the weak direction (0.5° here at 0.4 m, 3° tilt);
    # the position is far inside its bound.
    assert t_err <= 0.5
    tip = np.asarray(truth.matrix() @ np.r_[TAG_TO_TIP.t_mm, 1.0])[:3] / 1000.0
    np.testing.assert_allclose(seen.tip_cam_m, tip, atol=1e-3)
    assert seen.distance_mm == pytest.approx(np.linalg.norm(truth.t_mm), abs=1.0)


def test_refinement_is_what_makes_frontal_views_accurate(detector):
    # pupil-apriltags' own corners are ~0.2 px off; at 0.45 m head-on that is several degrees.
    truth = look_at(450.0, 5.0, 0.0, 0.0)
    img = render_tag(7, 32.0, truth)
    own = detect_tag_pose(img, TAG, CAMERA, detector=detector, refine=False)
    refined = detect_tag_pose(img, TAG, CAMERA, detector=detector)
    assert pose_error(own.cam_tag(), truth)[1] > 2.0
    assert pose_error(refined.cam_tag(), truth)[1] < 1.0


def _project(truth: Pose, size_mm: float) -> np.ndarray:
    h = size_mm / 2.0
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    m = truth.matrix()
    pc = obj @ m[:3, :3].T + m[:3, 3]
    return np.column_stack([FX * pc[:, 0] / pc[:, 2] + CX, FY * pc[:, 1] / pc[:, 2] + CY])


def test_pupil_apriltags_corners_sit_half_a_pixel_from_opencvs(detector):
    poses = [look_at(250.0, 20.0, 30.0, 10.0), look_at(300.0, 0.0, 0.0, 45.0, (40.0, 20.0)),
             look_at(350.0, 30.0, 100.0, -60.0, (-30.0, -20.0))]
    offsets, bias_plain, bias_shifted = [], [], []
    for truth in poses:
        img = render_tag(7, 32.0, truth)
        [d] = detector.detect(img)
        offsets.append(np.asarray(d.corners) - _project(truth, 32.0))
        for params, out in (((FX, FY, CX, CY), bias_plain), ((FX, FY, CX + 0.5, CY + 0.5), bias_shifted)):
            [p] = detector.detect(img, True, params, 0.032)
            # Lateral error in px at the tag's distance: what a principal-point error does.
            out.append((p.pose_t.ravel()[:2] * 1000.0 - truth.t_mm[:2]) * FX / truth.t_mm[2])
    mean_offset = np.mean(offsets, axis=(0, 1))
    np.testing.assert_allclose(mean_offset, [0.5, 0.5], atol=0.15)
    # Without the shift the tag comes out +0.5 px to the right and down; with it, unbiased.
    np.testing.assert_allclose(np.mean(bias_plain, axis=0), [0.5, 0.5], atol=0.2)
    assert np.all(np.abs(np.mean(bias_shifted, axis=0)) < 0.2)
    # detect_tag_pose reports corners in OpenCV's convention.
    seen = detect_tag_pose(render_tag(7, 32.0, poses[0]), TAG, CAMERA, detector=detector)
    np.testing.assert_allclose(seen.corners_px, _project(poses[0], 32.0), atol=0.1)


def test_opencvs_marker_image_is_the_canonical_tag_turned_180_degrees(detector):
    import cv2

    truth = look_at(300.0, 15.0, 40.0, 25.0)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    as_drawn = np.pad(cv2.aruco.generateImageMarker(dictionary, 7, 8, borderBits=1), 1, constant_values=255)
    img = render(tag_texture(7, 32.0, as_drawn), truth, fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
    seen = detect_tag_pose(img, TAG, CAMERA, detector=detector)
    turned = truth.rotation * Rotation.from_euler("z", 180.0, degrees=True)
    assert seen.tag_id == 7
    assert np.degrees((Rotation.from_matrix(seen.R_cam_tag).inv() * turned).magnitude()) < 0.5


def test_a_tag_with_another_id_is_not_found(detector):
    img = render_tag(12, 32.0, look_at(300.0))
    with pytest.raises(LocalizationError, match=r"tag tag36h11 id 7 not found in the frame \(saw tag36h11 ids 12\)"):
        detect_tag_pose(img, TAG, CAMERA, detector=detector)


def test_an_empty_frame_is_a_recoverable_localization_error(detector):
    with pytest.raises(LocalizationError, match=r"not found in the frame$") as info:
        detect_tag_pose(np.full((H, W), 150, np.uint8), TAG, CAMERA, detector=detector)
    assert isinstance(info.value, HardwareError) and info.value.recoverable


def test_the_same_id_twice_is_refused(detector):
    left = render_tag(7, 32.0, look_at(300.0, offset_mm=(-80.0, 0.0)))
    right = render_tag(7, 32.0, look_at(300.0, offset_mm=(80.0, 0.0)))
    img = np.where(np.arange(W)[None, :] < W // 2, left, right).astype(np.uint8)
    with pytest.raises(LocalizationError, match="seen 2 times"):
        detect_tag_pose(img, TAG, CAMERA, detector=detector)


def test_a_weak_decode_is_refused(detector):
    strict = TagConfig(tag_id=7, size_mm=32.0, tag_to_tip=TAG_TO_TIP, hand_eye=HAND_EYE, min_decision_margin=500.0)
    with pytest.raises(LocalizationError, match="decision margin"):
        detect_tag_pose(render_tag(7, 32.0, look_at(300.0)), strict, CAMERA, detector=detector)


def test_bgr_frames_are_accepted(detector):
    img = render_tag(7, 32.0, look_at(300.0, 10.0))
    seen = detect_tag_pose(np.dstack([img] * 3), TAG, CAMERA, detector=detector)
    assert pose_error(seen.cam_tag(), look_at(300.0, 10.0))[0] < 0.5


# --- the strip frame in the base frame ---------------------------------------------------

PALM_DOWN = (math.pi, 0.0, 0.0)
# The camera then sits at (400, 55, 345) in the base frame, looking straight down.
BASE_TCP = Pose((400.0, 100.0, 330.0), PALM_DOWN)


def strip_at(x_mm: float, y_mm: float, z_mm: float = 0.0, yaw_deg: float = 0.0, tilt_deg_: float = 0.0) -> Pose:
    rot = Rotation.from_euler("z", yaw_deg, degrees=True) * Rotation.from_euler("y", tilt_deg_, degrees=True)
    return Pose((x_mm, y_mm, z_mm), tuple(rot.as_rotvec()))


def frame_of(base_strip: Pose, base_tcp: Pose = BASE_TCP, **kwargs) -> np.ndarray:
    base_tag = base_strip @ TAG_TO_TIP.inverse()
    return render_tag(7, 32.0, cam_tag_in_scene(base_tcp, HAND_EYE, base_tag), **kwargs)


@pytest.mark.parametrize(("x", "y", "yaw"), [(430.0, 60.0, 0.0), (470.0, 40.0, 25.0), (380.0, 80.0, -160.0)])
def test_locate_recovers_the_strip_frame_in_the_base_frame(x, y, yaw):
    truth = strip_at(x, y, 0.0, yaw)
    loc = AprilTagLocalizer(TAG, CAMERA, expected_strip=strip_at(x + 10, y - 10), table_z_mm=0.0)
    fix = loc.locate(frame_of(truth, noise_sigma=1.5), BASE_TCP)
    t_err, r_err = pose_error(fix.base_strip, truth)
    assert t_err <= 2.0 and r_err <= 1.0
    assert fix.evidence["tag_id"] == 7 and fix.evidence["decision_margin"] > 50
    assert fix.evidence["distance_mm"] == pytest.approx(
        np.linalg.norm(cam_tag_in_scene(BASE_TCP, HAND_EYE, truth @ TAG_TO_TIP.inverse()).t_mm), abs=1.0)
    assert fix.evidence["tilt_deg"] < 1.0 and abs(fix.evidence["height_mm"]) < 2.0
    assert fix.evidence["offset_mm"] == pytest.approx(math.hypot(10, 10), abs=2.0)


def test_locate_uses_the_tcp_pose_it_is_given():
    truth = strip_at(450.0, 140.0, 0.0, 10.0)
    moved = Pose((420.0, 90.0, 300.0), tuple((Rotation.from_euler("z", 30, degrees=True) * Rotation.from_rotvec(PALM_DOWN)).as_rotvec()))
    loc = AprilTagLocalizer(TAG, CAMERA)
    fix = loc.locate(frame_of(truth, base_tcp=moved), moved)
    assert pose_error(fix.base_strip, truth)[0] <= 2.0
    # The same frame explained with the wrong TCP pose puts the strip elsewhere.
    assert loc.locate(frame_of(truth, base_tcp=moved), moved.offset(dx_mm=20.0)).base_strip.distance_mm(truth) > 15


@pytest.mark.parametrize(
    ("truth", "kwargs", "reason"),
    [
        (strip_at(450.0, 140.0, 0.0, 0.0, 25.0), {}, r"strip plane tilted 25\.\d° from the table \(limit 10°\)"),
        (strip_at(450.0, 140.0, 40.0), {"table_z_mm": 0.0}, r"strip tip 40\.\d mm from the table plane"),
        (strip_at(450.0, 140.0), {"expected_strip": strip_at(520.0, 140.0)}, r"strip tip 7\d\.\d mm from where it is expected"),
    ],
)
def test_implausible_poses_are_localization_errors(truth, kwargs, reason):
    loc = AprilTagLocalizer(TAG, CAMERA, **kwargs)
    with pytest.raises(LocalizationError, match=r"^implausible strip pose: .*" + reason) as info:
        loc.locate(frame_of(truth), BASE_TCP)
    assert info.value.recoverable


def test_a_tag_outside_the_distance_range_is_implausible():
    near = TagConfig(tag_id=7, size_mm=32.0, tag_to_tip=TAG_TO_TIP, hand_eye=HAND_EYE,
                     min_distance_mm=100.0, max_distance_mm=250.0)
    with pytest.raises(LocalizationError, match=r"tag 3\d\d mm from the camera, outside 100\.\.250 mm"):
        AprilTagLocalizer(near, CAMERA).locate(frame_of(strip_at(430.0, 150.0)), BASE_TCP)


def test_tilt_is_measured_from_the_base_z_axis():
    assert tilt_deg(strip_at(0, 0, 0, 70.0)) == pytest.approx(0.0, abs=1e-9)
    assert tilt_deg(strip_at(0, 0, 0, 30.0, 12.0)) == pytest.approx(12.0)
    assert tilt_deg(Pose((0, 0, 0), (math.pi, 0, 0))) == pytest.approx(180.0)


def test_many_detectors_can_be_made_and_dropped():
    # pupil-apriltags' Detector.__del__ frees its family before the detector reads it; the
    # subclass in make_detector fixes the order. Without it this loop corrupts the heap.
    img = render_tag(7, 32.0, look_at(300.0))
    for _ in range(40):
        d = make_detector("tag36h11")
        assert [t.tag_id for t in d.detect(img)] == [7]
        del d
