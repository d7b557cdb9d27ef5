"""The vision success judge: lift the hand a few mm and see whether the strip's tag rose with it.

After the flex, a pinched strip moves with the hand; a strip left on the table does not. The
tag is located in the base frame before and after a small vertical lift, so the verdict does
not depend on the strip lying flat (a grasped strip is bent, which the localizer's
plausibility checks would reject).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from flexflip_cli.backends.base import Arm, Camera, Judgement, TrialContext
from flexflip_cli.errors import HardwareError
from flexflip_cli.geometry import Pose
from flexflip_cli.vision.localize import TagPose

# Below this fraction of the commanded lift the arm did not really lift: a fault, not a verdict.
_MIN_ACTUAL_LIFT_FRACTION = 0.5


class TagLocator(Protocol):
    def locate_tag(self, frame: np.ndarray, base_tcp: Pose) -> tuple[Pose, TagPose]:
        """T_base_tag (mm) from a frame taken with the TCP at `base_tcp`, and the detection."""


class VisionJudge:
    """`SuccessJudge`: success if the tag rises at least `min_rise_mm` when the hand lifts `lift_mm`.

    The hand lifts straight up (base +Z) from the trial's target and is lowered back to it,
    also when the tag is lost after the lift. A lost tag or a dropped frame is a recoverable
    `HardwareError` (the trial is a fault), never a failure.
    """

    def __init__(self, arm: Arm, camera: Camera, localizer: TagLocator, *, lift_mm: float = 5.0,
                 min_rise_mm: float | None = None, speed_mm_s: float = 20.0, accel_mm_s2: float = 200.0) -> None:
        if not lift_mm > 0:
            raise ValueError(f"lift_mm must be > 0, got {lift_mm}")
        min_rise = 0.5 * lift_mm if min_rise_mm is None else min_rise_mm
        if not 0 < min_rise <= lift_mm:
            raise ValueError(f"min_rise_mm must be within (0, lift_mm = {lift_mm}], got {min_rise}")
        if not (speed_mm_s > 0 and accel_mm_s2 > 0):
            raise ValueError("speed_mm_s and accel_mm_s2 must be > 0")
        self.arm, self.camera, self.localizer = arm, camera, localizer
        self.lift_mm, self.min_rise_mm = lift_mm, min_rise
        self.speed_mm_s, self.accel_mm_s2 = speed_mm_s, accel_mm_s2

    def _tag_now(self) -> tuple[Pose, Pose, TagPose]:
        tcp = self.arm.read_pose()
        base_tag, seen = self.localizer.locate_tag(self.camera.grab(), tcp)
        return tcp, base_tag, seen

    def judge(self, ctx: TrialContext) -> Judgement:
        """Lift, look, lower; the evidence is in mm."""
        tcp0, tag0, seen0 = self._tag_now()
        self.arm.move_to(ctx.target.offset(dz_mm=self.lift_mm), speed_mm_s=self.speed_mm_s,
                         accel_mm_s2=self.accel_mm_s2)
        try:
            tcp1, tag1, seen1 = self._tag_now()
        finally:
            self.arm.move_to(ctx.target, speed_mm_s=self.speed_mm_s, accel_mm_s2=self.accel_mm_s2)
        lift = tcp1.t_mm[2] - tcp0.t_mm[2]
        if lift < _MIN_ACTUAL_LIFT_FRACTION * self.lift_mm:
            raise HardwareError(f"vision judge: the hand rose {lift:.1f} mm of the {self.lift_mm:g} mm commanded")
        rise = tag1.t_mm[2] - tag0.t_mm[2]
        evidence = {
            "tag_rise_mm": round(rise, 3),
            "lift_mm": round(lift, 3),
            "min_rise_mm": self.min_rise_mm,
            "tag_shift_mm": round(float(np.hypot(tag1.t_mm[0] - tag0.t_mm[0], tag1.t_mm[1] - tag0.t_mm[1])), 3),
            "tag_distance_mm": round(seen1.distance_mm, 1),
            "decision_margin": round(min(seen0.decision_margin, seen1.decision_margin), 1),
        }
        if rise >= self.min_rise_mm:
            return Judgement("success", None, evidence)
        # The tag stayed put while the hand rose: the strip was left on the table.
        return Judgement("failure", "stuck_on_table", evidence)
