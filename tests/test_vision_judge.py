"""The vision judge on a fake arm whose camera renders the tag where the strip really is."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexflip_cli.backends.base import ArmStatus, StripFix, TrialContext
from flexflip_cli.errors import HardwareError, LocalizationError
from flexflip_cli.geometry import Pose, hand_in_strip
from tests.fakes.replay_camera import ReplayCamera
from flexflip_cli.vision.config import CameraConfig, TagConfig
from flexflip_cli.vision.judge import VisionJudge
from flexflip_cli.vision.localize import AprilTagLocalizer
from vision_render import C525_720P, cam_tag_in_scene, render_tag

FX, FY, CX, CY, W, H = C525_720P
CAMERA = CameraConfig(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
TAG_TO_TIP = Pose((-25.0, 0.0, 0.0), (math.pi, 0.0, 0.0))
HAND_EYE = Pose((0.0, 20.0, -15.0), (0.0, 0.0, 0.0))
TAG = TagConfig(tag_id=7, size_mm=32.0, tag_to_tip=TAG_TO_TIP, hand_eye=HAND_EYE)
STRIP = Pose((450.0, 60.0, 0.0), (0.0, 0.0, math.radians(10.0)))


class FakeArm:
    """Goes where it is told (unless `stuck`), records every move."""

    def __init__(self, pose: Pose, stuck: bool = False) -> None:
        self.pose, self.stuck = pose, stuck
        self.moves: list[tuple[Pose, float, float]] = []

    def move_to(self, pose: Pose, *, speed_mm_s: float, accel_mm_s2: float) -> None:
        self.moves.append((pose, speed_mm_s, accel_mm_s2))
        if not self.stuck:
            self.pose = pose

    def stop(self) -> None: ...
    def read_pose(self) -> Pose:
        return self.pose

    def is_pose_safe(self, pose: Pose) -> bool:
        return True

    def status(self) -> ArmStatus:
        return ArmStatus(connected=True)

    def close(self) -> None: ...


class Scene:
    """A strip on the table, pinched by the hand (it moves with the TCP) or not."""

    def __init__(self, arm: FakeArm, grasped: bool, lose_after_lift: bool = False) -> None:
        self.arm, self.grasped, self.lose_after_lift = arm, grasped, lose_after_lift
        self.start = arm.pose
        self.base_tag0 = STRIP @ TAG_TO_TIP.inverse()

    def render(self) -> np.ndarray:
        tcp = self.arm.read_pose()
        if self.lose_after_lift and tcp != self.start:
            return np.full((H, W), 150, np.uint8)
        base_tag = tcp @ self.start.inverse() @ self.base_tag0 if self.grasped else self.base_tag0
        return render_tag(7, 32.0, cam_tag_in_scene(tcp, HAND_EYE, base_tag), supersample=4, noise_sigma=1.0)


@pytest.fixture(scope="module")
def localizer():
    return AprilTagLocalizer(TAG, CAMERA)


def setup(grasped: bool, localizer, **kwargs):
    target = STRIP @ hand_in_strip(60.0, 125.0, 3.0)
    arm = FakeArm(target, stuck=kwargs.pop("stuck", False))
    scene = Scene(arm, grasped, kwargs.pop("lose_after_lift", False))
    camera = ReplayCamera(renderer=scene.render, drop_at=kwargs.pop("drop_at", ()))
    ctx = TrialContext(0, 60.0, 125.0, 3.0, target, StripFix(STRIP))
    return VisionJudge(arm, camera, localizer, **kwargs), arm, camera, ctx


def test_a_grasped_strip_rises_with_the_hand(localizer):
    judge, arm, camera, ctx = setup(True, localizer, lift_mm=5.0, speed_mm_s=15.0, accel_mm_s2=100.0)
    verdict = judge.judge(ctx)
    assert verdict.outcome == "success" and verdict.failure_mode is None
    assert verdict.evidence["lift_mm"] == pytest.approx(5.0)
    assert verdict.evidence["tag_rise_mm"] == pytest.approx(5.0, abs=0.5)
    assert verdict.evidence["tag_shift_mm"] < 0.5
    # Straight up from the target, then back down to it, at the judge's speed.
    assert [m[0] for m in arm.moves] == [ctx.target.offset(dz_mm=5.0), ctx.target]
    assert all(m[1:] == (15.0, 100.0) for m in arm.moves)
    assert camera.calls == ["grab", "grab"]


def test_a_strip_left_on_the_table_is_a_failure(localizer):
    judge, arm, _, ctx = setup(False, localizer, lift_mm=4.0)
    verdict = judge.judge(ctx)
    assert (verdict.outcome, verdict.failure_mode) == ("failure", "stuck_on_table")
    assert abs(verdict.evidence["tag_rise_mm"]) < 0.5 and verdict.evidence["lift_mm"] == pytest.approx(4.0)
    assert verdict.evidence["min_rise_mm"] == 2.0
    assert arm.pose == ctx.target


def test_a_tag_lost_after_the_lift_is_a_fault_and_the_hand_is_lowered(localizer):
    judge, arm, _, ctx = setup(True, localizer, lose_after_lift=True)
    with pytest.raises(LocalizationError, match="not found") as info:
        judge.judge(ctx)
    assert info.value.recoverable
    assert arm.moves[-1][0] == ctx.target and arm.pose == ctx.target


def test_a_dropped_frame_after_the_lift_is_a_fault_and_the_hand_is_lowered(localizer):
    judge, arm, _, ctx = setup(True, localizer, drop_at={1})
    with pytest.raises(HardwareError, match="dropped frame 1"):
        judge.judge(ctx)
    assert [m[0] for m in arm.moves] == [ctx.target.offset(dz_mm=5.0), ctx.target]


def test_a_dropped_frame_before_the_lift_moves_nothing(localizer):
    judge, arm, _, ctx = setup(True, localizer, drop_at={0})
    with pytest.raises(HardwareError):
        judge.judge(ctx)
    assert arm.moves == []


def test_an_arm_that_did_not_lift_is_a_fault_not_a_failure(localizer):
    judge, _, _, ctx = setup(False, localizer, stuck=True)
    with pytest.raises(HardwareError, match=r"the hand rose 0\.0 mm of the 5 mm commanded"):
        judge.judge(ctx)


@pytest.mark.parametrize("kwargs", [{"lift_mm": 0.0}, {"lift_mm": 5.0, "min_rise_mm": 6.0},
                                    {"min_rise_mm": 0.0}, {"speed_mm_s": 0.0}])
def test_impossible_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        VisionJudge(FakeArm(Pose()), ReplayCamera([np.zeros((1, 1), np.uint8)]), None, **kwargs)  # type: ignore[arg-type]
