"""The [camera] and [tag] tables: what validates, and the key every error names."""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources

import numpy as np
import pytest
from hypothesis import given, strategies as st

from flexflip_cli.errors import ProfileError
from flexflip_cli.vision.config import CameraConfig, TagConfig


def example_tables() -> dict:
    text = resources.files("flexflip_cli.vision").joinpath("example_profile_tables.toml").read_text()
    return tomllib.loads(text)


def test_example_tables_validate_to_the_documented_values():
    d = example_tables()
    cam = CameraConfig.from_mapping(d["camera"], "camera")
    tag = TagConfig.from_mapping(d["tag"], "tag")
    assert (cam.width, cam.height, cam.fx, cam.cx) == (1280, 720, 1070.0, 639.5)
    assert cam.distorted and len(cam.dist) == 5
    np.testing.assert_allclose(cam.matrix(), [[1070, 0, 639.5], [0, 1070, 359.5], [0, 0, 1]])
    assert (tag.family, tag.tag_id, tag.size_mm, tag.cells) == ("tag36h11", 0, 32.0, 8)
    # 180° about x: the strip's Z (up) is the tag's −z (the tag's z points into the table).
    np.testing.assert_allclose(tag.tag_to_tip.rotation.apply([0, 0, 1]), [0, 0, -1], atol=1e-12)
    assert tag.tag_to_tip.t_mm == (-25.0, 0.0, 0.0)
    assert (tag.min_distance_mm, tag.max_distance_mm) == (100.0, 800.0)


def test_defaults_fill_in_what_is_optional():
    cam = CameraConfig.from_mapping({"fx": 900, "fy": 900, "cx": 320, "cy": 240, "width": 640, "height": 480})
    assert cam.device == 0 and cam.dist == () and not cam.distorted and cam.drop_frames == 2
    assert isinstance(cam.fx, float)
    tag = TagConfig.from_mapping({"id": 3, "size_mm": 30, "tag_to_tip": {}, "hand_eye": {"t_mm": [1, 2, 3]}})
    assert tag.family == "tag36h11" and tag.tag_to_tip.t_mm == (0.0, 0.0, 0.0)
    assert tag.hand_eye.t_mm == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    ("table", "key", "value", "message"),
    [
        ("tag", "size_mm", 0, "tag.size_mm: must be > 0"),
        ("tag", "size_mm", "32", "tag.size_mm: must be a number"),
        ("tag", "id", 587, "tag.id: must be within 0..586 for tag36h11"),
        ("tag", "id", 1.0, "tag.id: must be an integer"),
        ("tag", "id", True, "tag.id: must be an integer"),
        ("tag", "family", "tag36h10", "tag.family: must be one of"),
        ("tag", "colour", "red", "tag.colour: unknown key"),
        ("tag", "tag_to_tip", {"t_mm": [1, 2]}, "tag.tag_to_tip.t_mm: must have 3 numbers"),
        ("tag", "hand_eye", {"rotvec": [0, 0, 0]}, "tag.hand_eye.rotvec: unknown key"),
        ("tag", "hand_eye", [0, 0, 0], "tag.hand_eye: must be a table"),
        ("tag", "distance_range_mm", [500, 100], "tag.distance_range_mm: must be [min, max]"),
        ("tag", "max_tilt_deg", 120, "tag.max_tilt_deg: must be within (0, 90]"),
        ("tag", "max_offset_mm", math.inf, "tag.max_offset_mm: must be a number"),
        ("camera", "fx", -1, "camera.fx: must be > 0"),
        ("camera", "cx", 2000, "camera.cx: must be within 0..width (1280)"),
        ("camera", "dist", [0.1, 0.2, 0.3], "camera.dist: must have 0 or 4 or 5 or 8 or 12 or 14 numbers"),
        ("camera", "device", -1, "camera.device: must be a device index >= 0 or a path"),
        ("camera", "device", "", "camera.device: must be a device index >= 0 or a path"),
        ("camera", "drop_frames", -1, "camera.drop_frames: must be >= 0"),
        ("camera", "resolution", [1280, 720], "camera.resolution: unknown key"),
    ],
)
def test_bad_values_name_their_key(table, key, value, message):
    d = copy.deepcopy(example_tables())
    d[table][key] = value
    build = TagConfig.from_mapping if table == "tag" else CameraConfig.from_mapping
    with pytest.raises(ProfileError) as info:
        build(d[table], table)
    assert str(info.value).startswith(message)


@pytest.mark.parametrize(("table", "key"), [("tag", "id"), ("tag", "size_mm"), ("tag", "hand_eye"), ("camera", "fy")])
def test_required_keys_are_reported_missing(table, key):
    d = copy.deepcopy(example_tables())
    del d[table][key]
    build = TagConfig.from_mapping if table == "tag" else CameraConfig.from_mapping
    with pytest.raises(ProfileError, match=rf"^{table}\.{key}: missing"):
        build(d[table], table)


def test_where_prefixes_the_key():
    with pytest.raises(ProfileError, match=r"^devices\.cam2\.fx: missing"):
        CameraConfig.from_mapping({"fy": 1, "cx": 1, "cy": 1}, "devices.cam2")
    with pytest.raises(ProfileError, match=r"^camera: must be a table"):
        CameraConfig.from_mapping([1, 2], "camera")  # type: ignore[arg-type]


@given(st.lists(st.floats(-360, 360), min_size=3, max_size=3), st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
def test_pose_tables_round_trip_their_rotation_in_degrees(rotvec_deg, t_mm):
    tag = TagConfig.from_mapping({"id": 1, "size_mm": 30, "tag_to_tip": {"t_mm": t_mm, "rotvec_deg": rotvec_deg},
                                  "hand_eye": {}})
    np.testing.assert_allclose(np.degrees(tag.tag_to_tip.rotvec), rotvec_deg, atol=1e-9)
    np.testing.assert_allclose(tag.tag_to_tip.t_mm, t_mm)


def test_vision_modules_import_no_hardware_library():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import flexflip_cli.vision.config, flexflip_cli.vision.camera, flexflip_cli.vision.localize\n"
        "import flexflip_cli.vision.tagprint, flexflip_cli.vision.judge, flexflip_cli.cli_vision\n"
        "print(sorted(m for m in ('cv2', 'pupil_apriltags', 'PIL') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
