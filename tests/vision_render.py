"""Render planar textures (AprilTags, printed tag sheets) into ideal pinhole images at known poses.

The renderer is the ground truth the vision tests measure against, so it is written to be exact
rather than fast: every output pixel is the mean of `supersample`² point samples of the texture,
taken at the sub-pixel centres, so edges are anti-aliased with no half-pixel bias.

Conventions (OpenCV's): pixel (u, v) has its centre at integer (u, v) and covers
[u − ½, u + ½] × [v − ½, v + ½]; a camera point (X, Y, Z) projects to u = fx·X/Z + cx.
A texture's plane frame has x along its columns, y along its rows and z into the texture, the
frame pupil-apriltags gives a tag (x right, y down, z into the tag as printed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from flexflip_cli.geometry import Pose

C525_720P = (1070.0, 1070.0, 639.5, 359.5, 1280, 720)  # fx, fy, cx, cy, width, height (px)


@dataclass(frozen=True)
class Texture:
    """A grey image lying in a plane: `mm_per_px` per texture pixel, `origin_px` at the frame origin."""

    image: np.ndarray
    mm_per_px: float
    origin_px: tuple[float, float]  # (column, row) of the plane frame's origin, pixel-centre units


def canonical_tag_bitmap(tag_id: int) -> np.ndarray:
    """A tag36h11 tag as printed: one pixel per cell, 10×10 with its white border (255 / 0)."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    black_square = cv2.aruco.generateImageMarker(dictionary, tag_id, 8, borderBits=1)
    # OpenCV draws the canonical AprilTag turned by 180°.
    black_square = np.rot90(black_square, 2)
    return np.pad(black_square, 1, constant_values=255)


def tag_texture(tag_id: int, size_mm: float, bitmap: np.ndarray | None = None) -> Texture:
    """The tag (black square edge `size_mm`) with its origin at the tag's centre."""
    image = canonical_tag_bitmap(tag_id) if bitmap is None else bitmap
    cell_mm = size_mm / (image.shape[0] - 2)
    centre = (image.shape[1] - 1) / 2.0
    return Texture(image, cell_mm, (centre, (image.shape[0] - 1) / 2.0))


def look_at(distance_mm: float, tilt_deg: float = 0.0, tilt_axis_deg: float = 0.0,
            roll_deg: float = 0.0, offset_mm: tuple[float, float] = (0.0, 0.0)) -> Pose:
    """T_cam_plane: the plane `distance_mm` ahead, tilted about an in-plane axis, rolled about its normal.

    `offset_mm` shifts the plane's origin sideways (camera x, y) so it need not sit on the axis.
    """
    axis = np.array([np.cos(np.radians(tilt_axis_deg)), np.sin(np.radians(tilt_axis_deg)), 0.0])
    rot = Rotation.from_rotvec(axis * np.radians(tilt_deg)) * Rotation.from_euler("z", roll_deg, degrees=True)
    t = (float(offset_mm[0]), float(offset_mm[1]), float(distance_mm))
    return Pose(t, tuple(float(v) for v in rot.as_rotvec()))


def render(texture: Texture, cam_plane: Pose, *, fx: float, fy: float, cx: float, cy: float,
           width: int, height: int, background: float = 150.0, supersample: int = 8,
           noise_sigma: float = 0.0, seed: int = 0) -> np.ndarray:
    """An H×W uint8 image of `texture` seen from a camera at T_cam_plane = `cam_plane` (mm)."""
    img = np.full((height, width), float(background))
    m = cam_plane.matrix()
    r, t = m[:3, :3], m[:3, 3]
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # Plane (x, y) in mm → image (u, v): the homography K [r1 r2 t].
    h_plane_img = k @ np.column_stack([r[:, 0], r[:, 1], t])
    h_img_plane = np.linalg.inv(h_plane_img)

    th, tw = texture.image.shape
    ox, oy = texture.origin_px
    s = texture.mm_per_px
    corners = np.array([[-0.5 - ox, -0.5 - oy], [tw - 0.5 - ox, -0.5 - oy],
                        [tw - 0.5 - ox, th - 0.5 - oy], [-0.5 - ox, th - 0.5 - oy]]) * s
    proj = h_plane_img @ np.column_stack([corners, np.ones(4)]).T
    if np.any(proj[2] <= 0):
        raise ValueError("the texture is not entirely in front of the camera")
    uv = proj[:2] / proj[2]
    u0, v0 = (max(int(np.floor(uv[i].min())) - 1, 0) for i in (0, 1))
    u1 = min(int(np.ceil(uv[0].max())) + 2, width)
    v1 = min(int(np.ceil(uv[1].max())) + 2, height)
    if u0 < u1 and v0 < v1:
        n = supersample
        sub = (np.arange(n) + 0.5) / n - 0.5
        us = (np.arange(u0, u1)[:, None] + sub[None, :]).ravel()
        vs = (np.arange(v0, v1)[:, None] + sub[None, :]).ravel()
        a = h_img_plane
        # Broadcast rows against columns instead of building full sample grids twice over.
        w = (a[2, 0] * us)[None, :] + (a[2, 1] * vs + a[2, 2])[:, None]
        px = ((a[0, 0] * us)[None, :] + (a[0, 1] * vs + a[0, 2])[:, None]) / w
        py = ((a[1, 0] * us)[None, :] + (a[1, 1] * vs + a[1, 2])[:, None]) / w
        col = np.floor(px / s + (ox + 0.5)).astype(np.int32)
        row = np.floor(py / s + (oy + 0.5)).astype(np.int32)
        inside = (col >= 0) & (col < tw) & (row >= 0) & (row < th)
        padded = np.pad(texture.image.astype(np.float32), ((0, 1), (0, 0)), constant_values=background)
        # Samples outside the texture read the padding row: one gather, no boolean scatter.
        samples = padded[np.where(inside, row, th), np.where(inside, col, 0)]
        hh, ww = v1 - v0, u1 - u0
        img[v0:v1, u0:u1] = samples.reshape(hh, n, ww, n).mean(axis=(1, 3))
    if noise_sigma > 0:
        img += np.random.default_rng(seed).normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_tag(tag_id: int, size_mm: float, cam_tag: Pose, camera: tuple = C525_720P,
               **kwargs: float) -> np.ndarray:
    """A tag36h11 tag of black-square edge `size_mm` at T_cam_tag = `cam_tag` (mm)."""
    fx, fy, cx, cy, width, height = camera
    return render(tag_texture(tag_id, size_mm), cam_tag, fx=fx, fy=fy, cx=cx, cy=cy,
                  width=width, height=height, **kwargs)


def cam_tag_in_scene(base_tcp: Pose, hand_eye: Pose, base_tag: Pose) -> Pose:
    """T_cam_tag for a camera at T_base_tcp · T_tcp_cam looking at a tag at T_base_tag (mm)."""
    return (base_tcp @ hand_eye).inverse() @ base_tag


def pose_error(measured: Pose, truth: Pose) -> tuple[float, float]:
    """(translation error in mm, rotation error in degrees) between two poses."""
    delta = measured.rotation.inv() * truth.rotation
    return (float(np.linalg.norm(np.subtract(measured.t_mm, truth.t_mm))),
            float(np.degrees(delta.magnitude())))
