"""The `tag` and `locate` commands through a small typer app, as the main app will call them."""

from __future__ import annotations

import json
import math
import shutil
from importlib import resources

import numpy as np
import pytest
import typer
from PIL import Image
from typer.testing import CliRunner

from flexflip_cli.cli_vision import locate_command, tag_command
from flexflip_cli.geometry import Pose
from vision_render import C525_720P, Texture, look_at, pose_error, render, render_tag

FX, FY, CX, CY, W, H = C525_720P

app = typer.Typer()
app.command("tag")(tag_command)
app.command("locate")(locate_command)
runner = CliRunner()

PROFILE = """
name = "test rig"
[camera]
width = 1280
height = 720
fx = 1070.0
fy = 1070.0
cx = 639.5
cy = 359.5
[tag]
id = 7
size_mm = 32.0
tag_to_tip = { t_mm = [-25.0, 0.0, 0.0], rotvec_deg = [180.0, 0.0, 0.0] }
hand_eye = { t_mm = [0.0, 45.0, -15.0] }
"""


@pytest.fixture
def profile(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(PROFILE)
    return path


def save(tmp_path, frame, name="frame.png"):
    path = tmp_path / name
    Image.fromarray(frame).save(path)
    return path


@pytest.mark.parametrize(
    "truth",
    [look_at(200.0, 30.0, 45.0, 15.0, (10.0, 5.0)), look_at(350.0, 0.0, 0.0, 120.0), look_at(500.0, 45.0, 160.0, -30.0, (-40.0, 25.0))],
    ids=["200mm", "350mm", "500mm"],
)
def test_locate_json_gives_the_pose_within_2_mm_and_1_degree(tmp_path, profile, truth):
    path = save(tmp_path, render_tag(7, 32.0, truth, noise_sigma=1.5))
    result = runner.invoke(app, ["locate", "--image", str(path), "--profile", str(profile), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["tag_id"] == 7 and len(data["t_cam_tag_m"]) == 3 and len(data["tip_cam_m"]) == 3
    r = np.asarray(data["R_cam_tag"])
    assert r.shape == (3, 3)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, np.asarray(data["t_cam_tag_m"]) * 1000.0
    t_err, r_err = pose_error(Pose.from_matrix(m), truth)
    assert t_err <= 2.0 and r_err <= 1.0
    tip = (truth.matrix() @ [-25.0, 0.0, 0.0, 1.0])[:3] / 1000.0
    np.testing.assert_allclose(data["tip_cam_m"], tip, atol=2e-3)


def test_locate_undistorts_with_the_profiles_intrinsics(tmp_path):
    from test_vision_camera import DIST, camera, distort

    truth = look_at(300.0, 20.0, 30.0, 10.0, (120.0, 70.0))
    path = save(tmp_path, distort(render_tag(7, 32.0, truth), camera(dist=DIST)))
    plain, with_dist = tmp_path / "plain.toml", tmp_path / "dist.toml"
    plain.write_text(PROFILE)
    with_dist.write_text(PROFILE.replace("cy = 359.5", f"cy = 359.5\ndist = {list(DIST)}"))
    errors = {}
    for p in (plain, with_dist):
        result = runner.invoke(app, ["locate", "--image", str(path), "--profile", str(p), "--json"])
        assert result.exit_code == 0, result.output
        errors[p.stem] = np.linalg.norm(np.asarray(json.loads(result.stdout)["t_cam_tag_m"]) * 1000 - truth.t_mm)
    assert errors["dist"] < 1.0 < 3.0 < errors["plain"]


def test_locate_text_output(tmp_path, profile):
    path = save(tmp_path, render_tag(7, 32.0, look_at(300.0)))
    result = runner.invoke(app, ["locate", "--image", str(path), "--profile", str(profile)])
    assert result.exit_code == 0
    assert __import__("re").match(r"tag tag36h11 id 7: 299\.\d mm from the camera", result.stdout)
    assert "R_cam_tag = [+1.0000" in result.stdout


@pytest.mark.parametrize(
    ("setup", "code", "message"),
    [
        ("missing_image", 2, r"^flexflip: error: image not found: .*nowhere\.png$"),
        ("not_an_image", 2, r"^flexflip: error: cannot read .*junk\.png as an image$"),
        ("wrong_size", 2, r"^flexflip: error: .*small\.png: the frame is 640×480 px, the camera's intrinsics are for 1280×720$"),
        ("missing_profile", 2, r"^flexflip: error: profile not found: .*nowhere\.toml$"),
        ("bad_profile", 2, r"^flexflip: error: tag\.size_mm: must be > 0$"),
        ("no_tag", 1, r"^flexflip: error: tag tag36h11 id 7 not found in the frame \(saw tag36h11 ids 9\)$"),
    ],
)
def test_locate_failures_are_one_line(tmp_path, profile, setup, code, message):
    image = save(tmp_path, render_tag(7, 32.0, look_at(300.0)))
    if setup == "missing_image":
        image = tmp_path / "nowhere.png"
    elif setup == "not_an_image":
        image = tmp_path / "junk.png"
        image.write_text("not a png")
    elif setup == "wrong_size":
        image = save(tmp_path, np.zeros((480, 640), np.uint8), "small.png")
    elif setup == "missing_profile":
        profile = tmp_path / "nowhere.toml"
    elif setup == "bad_profile":
        profile.write_text(PROFILE.replace("size_mm = 32.0", "size_mm = 0"))
    elif setup == "no_tag":
        image = save(tmp_path, render_tag(9, 32.0, look_at(300.0)))
    result = runner.invoke(app, ["locate", "--image", str(image), "--profile", str(profile), "--json"])
    assert result.exit_code == code
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and __import__("re").match(message, lines[0]), result.stderr
    assert "Traceback" not in result.output


def test_locate_reads_the_example_profile_tables(tmp_path):
    example = resources.files("flexflip_cli.vision").joinpath("example_profile_tables.toml")
    profile = tmp_path / "example.toml"
    shutil.copyfile(str(example), profile)
    path = save(tmp_path, render_tag(0, 32.0, look_at(300.0, 10.0)))
    result = runner.invoke(app, ["locate", "--image", str(path), "--profile", str(profile), "--json"])
    # The example's distortion is undone on an undistorted render: still close, still found.
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["tag_id"] == 0


def test_tag_command_writes_a_png_that_is_detected_back(tmp_path, profile):
    out = tmp_path / "tag7.png"
    result = runner.invoke(app, ["tag", "--id", "7", "--size-mm", "32", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith(f"wrote {out}: tag36h11 id 7, black square 32 mm at 298.45 dpi")
    with Image.open(out) as img:
        page, dpi = np.asarray(img), img.info["dpi"][0]
    # Where the tag sits on the page, measured from the page itself, not from the library.
    rows = np.flatnonzero((page[: page.shape[0] * 3 // 4] == 0).any(axis=1))
    cols = np.flatnonzero((page[: rows[-1] + 1] == 0).any(axis=0))
    centre = ((cols[0] + cols[-1]) / 2, (rows[0] + rows[-1]) / 2)
    truth = look_at(320.0, 20.0, 100.0, 0.0)
    frame = render(Texture(page, 25.4 / dpi, centre), truth, fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
    image = save(tmp_path, frame, "seen.png")
    result = runner.invoke(app, ["locate", "--image", str(image), "--profile", str(profile), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["tag_id"] == 7
    r = np.asarray(data["R_cam_tag"])
    # The page is not rolled: the tag's x axis points right on the image, y down (a 20° tilt
    # takes a few per cent off each).
    assert r[0, 0] > 0.9 and r[1, 1] > 0.9 and abs(r[1, 0]) < 0.1 and abs(r[0, 1]) < 0.1
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, np.asarray(data["t_cam_tag_m"]) * 1000.0
    assert pose_error(Pose.from_matrix(m), truth)[1] < 1.0
    assert np.linalg.norm(np.asarray(data["t_cam_tag_m"]) * 1000 - truth.t_mm) < 1.0  # right scale


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--id", "600", "--size-mm", "32"], r"tag id 600 does not exist in tag36h11"),
        (["--id", "1", "--size-mm", "-3"], r"tag size must be > 0 mm"),
        (["--id", "1", "--size-mm", "30", "--family", "tag99"], r"unknown tag family 'tag99'"),
    ],
)
def test_tag_command_bad_input_exits_2_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "tag.png"
    result = runner.invoke(app, ["tag", *args, "--out", str(out)])
    assert result.exit_code == 2
    assert result.stderr.startswith("flexflip: error: ") and message.replace("\\", "")[:10] in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_tag_command_refuses_unknown_formats(tmp_path):
    result = runner.invoke(app, ["tag", "--id", "1", "--size-mm", "30", "--out", str(tmp_path / "t.svg")])
    assert result.exit_code == 2 and "written as .png or .pdf" in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_tag_command_writes_pdf(tmp_path):
    out = tmp_path / "tag.pdf"
    result = runner.invoke(app, ["tag", "--id", "2", "--size-mm", "35", "--dpi", "600", "--out", str(out)])
    assert result.exit_code == 0 and out.read_bytes().startswith(b"%PDF")
    assert math.isclose(float(result.stdout.split(" at ")[1].split()[0]), 600.0, rel_tol=0.02)
