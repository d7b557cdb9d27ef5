"""Printable tags: exact scale, canonical orientation, detected back at a known pose."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from flexflip_cli.errors import InputError
from flexflip_cli.geometry import Pose
from flexflip_cli.vision.config import CameraConfig, TagConfig
from flexflip_cli.vision.localize import detect_tag_pose, make_detector
from flexflip_cli.vision.tagprint import make_tag_sheet, tag_bitmap, write_tag_sheet
from vision_render import C525_720P, Texture, canonical_tag_bitmap, look_at, pose_error, render

FX, FY, CX, CY, W, H = C525_720P
CAMERA = CameraConfig(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)


def black_square_extent_px(page: np.ndarray) -> tuple[int, int, int, int]:
    """(first row, last row, first column, last column) of the black square on a page."""
    rows = np.flatnonzero((page[: page.shape[0] * 3 // 4] == 0).any(axis=1))
    cols = np.flatnonzero((page[: rows[-1] + 1] == 0).any(axis=0))
    return rows[0], rows[-1], cols[0], cols[-1]


@pytest.mark.parametrize(("size_mm", "dpi"), [(32.0, 300.0), (35.5, 600.0), (40.0, 150.0)])
def test_the_black_square_prints_at_exactly_the_size_asked_for(tmp_path, size_mm, dpi):
    sheet = make_tag_sheet(7, size_mm, dpi=dpi)
    out = write_tag_sheet(sheet, tmp_path / "tag.png")
    with Image.open(out) as img:
        recorded = img.info["dpi"]
        pixels = np.asarray(img)
    assert abs(recorded[0] - dpi) / dpi < 0.02 and recorded[0] == pytest.approx(recorded[1])
    np.testing.assert_array_equal(pixels, sheet.image)
    r0, r1, c0, c1 = black_square_extent_px(pixels)
    # The square is a whole number of pixels; at the recorded DPI that is `size_mm` (PNG keeps
    # its resolution in whole pixels per metre, hence the 0.01 mm).
    for n_px in (r1 - r0 + 1, c1 - c0 + 1):
        assert n_px * 25.4 / recorded[0] == pytest.approx(size_mm, abs=0.01)
    assert ((c0 + c1) / 2, (r0 + r1) / 2) == pytest.approx(sheet.tag_centre_px)


def test_the_page_holds_the_canonical_tag_the_test_renderer_uses():
    sheet = make_tag_sheet(11, 32.0)
    r0, r1, c0, c1 = black_square_extent_px(sheet.image)
    cell = (r1 - r0 + 1) // 8
    sampled = sheet.image[r0 - cell + cell // 2: r1 + cell: cell, c0 - cell + cell // 2: c1 + cell: cell]
    np.testing.assert_array_equal(sampled, canonical_tag_bitmap(11))
    np.testing.assert_array_equal(tag_bitmap("tag36h11", 11), canonical_tag_bitmap(11))


@pytest.mark.parametrize(("family", "tag_id"), [("tag36h11", 0), ("tag36h11", 586), ("tag25h9", 4), ("tag16h5", 29)])
def test_the_printed_tag_is_detected_upright_at_a_known_pose(tmp_path, family, tag_id):
    sheet = make_tag_sheet(tag_id, 32.0, family=family)
    with Image.open(write_tag_sheet(sheet, tmp_path / "tag.png")) as img:
        page = np.asarray(img)
        mm_per_px = 25.4 / img.info["dpi"][0]
    # The page seen from 0.3 m, slightly tilted, not rolled: upright on the image.
    truth = look_at(300.0, 12.0, 30.0, 0.0, (15.0, -10.0))
    frame = render(Texture(page, mm_per_px, sheet.tag_centre_px), truth, fx=FX, fy=FY, cx=CX, cy=CY,
                   width=W, height=H, background=90.0, noise_sigma=1.0)
    tag = TagConfig(tag_id=tag_id, size_mm=32.0, tag_to_tip=Pose(), hand_eye=Pose(), family=family)
    seen = detect_tag_pose(frame, tag, CAMERA, detector=make_detector(family))
    assert seen.tag_id == tag_id
    t_err, r_err = pose_error(seen.cam_tag(), truth)
    assert t_err < 1.0 and r_err < 1.0
    # Upright: the tag's x axis points right in the image, its y axis down.
    r = np.asarray(seen.R_cam_tag)
    assert r[:, 0] @ [1, 0, 0] > 0.97 and r[:, 1] @ [0, 1, 0] > 0.97


def test_pdf_output_has_the_page_size_of_the_print(tmp_path):
    sheet = make_tag_sheet(3, 32.0)
    data = write_tag_sheet(sheet, tmp_path / "tag.pdf").read_bytes()
    assert data.startswith(b"%PDF")
    [box] = re.findall(rb"/MediaBox\s*\[([^\]]*)\]", data)
    # Points are 1/72 in: the page's pixels at the sheet's DPI, so the square prints at 32 mm.
    width_pt, height_pt = (float(v) for v in box.split()[2:])
    assert width_pt == pytest.approx(sheet.image.shape[1] / sheet.dpi * 72, rel=1e-9)
    assert height_pt == pytest.approx(sheet.image.shape[0] / sheet.dpi * 72, rel=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tag_id": 587, "size_mm": 32.0}, r"tag id 587 does not exist in tag36h11 \(0\.\.586\)"),
        ({"tag_id": 1, "size_mm": 0.0}, r"tag size must be > 0 mm"),
        ({"tag_id": 1, "size_mm": 30.0, "family": "tag36h10"}, r"unknown tag family 'tag36h10'"),
        ({"tag_id": 1, "size_mm": 30.0, "dpi": 10.0}, r"dpi must be within 50\.\.2400"),
    ],
)
def test_impossible_tags_are_input_errors(kwargs, message):
    with pytest.raises(InputError, match=message):
        make_tag_sheet(**kwargs)


def test_unknown_output_formats_are_refused_and_nothing_is_written(tmp_path):
    with pytest.raises(InputError, match=r"written as \.png or \.pdf"):
        write_tag_sheet(make_tag_sheet(1, 30.0), tmp_path / "tag.svg")
    assert list(tmp_path.iterdir()) == []
