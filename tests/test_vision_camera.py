"""Cameras: OpenCV capture from a real image sequence, undistortion, and the mock's faults."""

from __future__ import annotations

import numpy as np
import pytest

from flexflip_cli.errors import HardwareError
from flexflip_cli.vision.camera import OpenCvCamera, Undistorter, undistort
from tests.fakes.replay_camera import ReplayCamera
from flexflip_cli.vision.config import CameraConfig, TagConfig
from flexflip_cli.geometry import Pose
from flexflip_cli.vision.localize import detect_tag_pose, make_detector
from vision_render import C525_720P, look_at, pose_error, render_tag

FX, FY, CX, CY, W, H = C525_720P
DIST = (0.12, -0.25, 0.001, -0.0015, 0.1)
TAG = TagConfig(tag_id=3, size_mm=32.0, tag_to_tip=Pose(), hand_eye=Pose())


def camera(**kw) -> CameraConfig:
    return CameraConfig(**{"fx": FX, "fy": FY, "cx": CX, "cy": CY, "width": W, "height": H, **kw})


def distort(ideal: np.ndarray, config: CameraConfig) -> np.ndarray:
    """What the lens makes of an ideal pinhole image: each raw pixel samples where it came from."""
    import cv2

    u, v = np.meshgrid(np.arange(config.width, dtype=np.float64), np.arange(config.height, dtype=np.float64))
    raw = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    ideal_uv = cv2.undistortPoints(raw, config.matrix(), np.asarray(config.dist), None, None, config.matrix(), criteria)
    maps = ideal_uv.reshape(config.height, config.width, 2).astype(np.float32)
    return cv2.remap(ideal, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderValue=150)


def write_sequence(tmp_path, frames) -> str:
    import cv2

    for i, f in enumerate(frames):
        assert cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), f)
    return str(tmp_path / "frame_%03d.png")


def test_opencv_camera_reads_undistorts_and_reports_the_end_as_a_dropped_frame(tmp_path):
    config = camera(dist=DIST, drop_frames=0)
    truth = [look_at(300.0, 20.0, 30.0, 10.0, (120.0, 70.0)), look_at(350.0, 10.0, 0.0, -40.0, (-130.0, -60.0))]
    ideal = [render_tag(3, 32.0, t) for t in truth]
    # The first frame is read when the camera opens (to check its size), as a webcam warms up.
    device = write_sequence(tmp_path, [ideal[0]] + [distort(f, config) for f in ideal])
    cam = OpenCvCamera(camera(dist=DIST, drop_frames=0, device=device))
    detector = make_detector("tag36h11")
    for t in truth:
        frame = cam.grab()
        assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
        seen = detect_tag_pose(frame, TAG, config, detector=detector)
        t_err, r_err = pose_error(seen.cam_tag(), t)
        assert t_err < 1.0 and r_err < 1.0
    with pytest.raises(HardwareError, match=r"dropped a frame") as info:
        cam.grab()
    assert info.value.recoverable
    cam.close()


def test_undistortion_is_what_makes_the_raw_frame_usable():
    config = camera(dist=DIST)
    truth = look_at(300.0, 20.0, 30.0, 10.0, (120.0, 70.0))
    raw = distort(render_tag(3, 32.0, truth), config)
    detector = make_detector("tag36h11")
    as_is = detect_tag_pose(raw, TAG, config, detector=detector)
    fixed = detect_tag_pose(undistort(raw, config), TAG, config, detector=detector)
    assert pose_error(as_is.cam_tag(), truth)[0] > 3.0
    assert pose_error(fixed.cam_tag(), truth)[0] < 1.0


def test_no_distortion_leaves_frames_untouched():
    frame = np.random.default_rng(0).integers(0, 256, (H, W), dtype=np.uint8)
    assert undistort(frame, camera()) is frame
    with pytest.raises(ValueError, match=r"the frame is 640×480 px, the camera's intrinsics are for 1280×720"):
        Undistorter(camera(dist=DIST))(np.zeros((480, 640), np.uint8))


def test_a_missing_camera_is_a_clear_hardware_error(tmp_path):
    with pytest.raises(HardwareError, match=r"camera '.*nowhere\.avi': could not be opened"):
        OpenCvCamera(camera(device=str(tmp_path / "nowhere.avi")))
    with pytest.raises(HardwareError, match=r"camera 57: could not be opened"):
        OpenCvCamera(camera(device=57))


def test_frames_of_the_wrong_size_are_refused_when_the_camera_opens(tmp_path):
    device = write_sequence(tmp_path, [np.zeros((480, 640), np.uint8)] * 2)
    with pytest.raises(HardwareError, match=r"the frame is 640×480 px, the camera's intrinsics are for 1280×720"):
        OpenCvCamera(camera(device=device))


def test_drop_frames_skips_stale_frames(tmp_path):
    frames = [np.full((H, W), 10 * i, np.uint8) for i in range(6)]
    cam = OpenCvCamera(camera(device=write_sequence(tmp_path, frames), drop_frames=2))
    # Frame 0 is read on opening; each grab discards two.
    assert cam.grab()[0, 0, 0] == 30
    with pytest.raises(HardwareError, match="dropped a frame"):
        cam.grab()
    cam.close()


class _HangingCapture:
    """A driver whose read never returns (a camera pulled out mid-stream)."""

    def __init__(self) -> None:
        import threading

        self.release_called = False
        self._never = threading.Event()

    def grab(self) -> bool:
        return True

    def read(self) -> tuple[bool, None]:
        self._never.wait()
        return False, None

    def release(self) -> None:
        self.release_called = True


def test_a_hanging_driver_fails_the_grab_instead_of_freezing_the_sweep(tmp_path):
    from tests.helpers import timed

    frames = [np.full((H, W), 10 * i, np.uint8) for i in range(3)]
    cam = OpenCvCamera(camera(device=write_sequence(tmp_path, frames), drop_frames=0, timeout_s=0.2))
    cam._cap.release()
    cam._cap = hanging = _HangingCapture()
    with timed() as t, pytest.raises(HardwareError, match="did not return within 1.2 s") as info:
        cam.grab()
    assert 1.1 < t.elapsed_s and t.within(1.2) and info.value.recoverable, t
    # Once hung, it stays refused at once (until reopened), and closing does not block on it.
    with timed() as t:
        with pytest.raises(HardwareError, match="hung on an earlier read"):
            cam.grab()
        cam.close()
    assert t.within(0.0) and not hanging.release_called, t


def test_mock_camera_replays_frames_and_drops_the_ones_it_is_told_to():
    frames = [np.full((2, 2), i, np.uint8) for i in range(3)]
    cam = ReplayCamera(frames, drop_at={1})
    assert cam.grab()[0, 0] == 0
    with pytest.raises(HardwareError, match="dropped frame 1") as info:
        cam.grab()
    assert info.value.recoverable
    assert [cam.grab()[0, 0] for _ in range(3)] == [2, 0, 1]
    cam.close()
    with pytest.raises(HardwareError, match="after close"):
        cam.grab()
    assert cam.calls == ["grab"] * 5 + ["close", "grab"] and cam.n_dropped == 1


def test_mock_camera_drop_rate_is_seeded_and_renderer_is_called_per_grab():
    counter = iter(range(10**6))

    def renderer():
        return np.full((1, 1), next(counter) % 256, np.uint8)

    def run(seed):
        cam = ReplayCamera(renderer=renderer, seed=seed, drop_rate=0.25)
        out = []
        for _ in range(400):
            try:
                cam.grab()
                out.append(True)
            except HardwareError:
                out.append(False)
        return out

    a = run(1)
    assert a == run(1) and a != run(2)
    assert 70 <= a.count(False) <= 130


def test_mock_camera_rejects_contradictory_setups():
    with pytest.raises(ValueError):
        ReplayCamera()
    with pytest.raises(ValueError):
        ReplayCamera([np.zeros((1, 1), np.uint8)], renderer=lambda: np.zeros((1, 1), np.uint8))
    with pytest.raises(ValueError):
        ReplayCamera([np.zeros((1, 1), np.uint8)], drop_rate=1.5)
