"""Printable AprilTags at exact scale, in the canonical orientation, with a caption.

The black square is a whole number of pixels per cell, so its edges are crisp; the resolution
recorded in the file is then adjusted (a fraction of a percent from the one asked for) so that
the square prints at exactly `size_mm` when printed at 100 %. OpenCV draws the canonical tag
turned by 180°; it is turned back here, so pupil-apriltags sees the printed tag with its x axis
to the right and its y axis down the page.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexflip_cli.errors import InputError
from flexflip_cli.vision.config import TAG_FAMILIES

MM_PER_INCH = 25.4
_OPENCV_DICTS = {"tag16h5": "DICT_APRILTAG_16h5", "tag25h9": "DICT_APRILTAG_25h9", "tag36h11": "DICT_APRILTAG_36h11"}
_MARGIN_MM = 5.0  # blank paper around the tag's own white border
_CAPTION_MM = 2.2  # caption text height: two lines about as wide as a 30-40 mm tag


@dataclass(frozen=True)
class TagSheet:
    """A page image (uint8 grey, 255 = paper) with the tag's geometry on it."""

    image: np.ndarray
    dpi: float
    family: str
    tag_id: int
    size_mm: float
    tag_centre_px: tuple[float, float]  # (column, row) of the black square's centre

    @property
    def mm_per_px(self) -> float:
        return MM_PER_INCH / self.dpi

    @property
    def caption(self) -> tuple[str, str]:
        """Two lines: what the tag is, and how to print it."""
        return (f"{self.family} id {self.tag_id}, {self.size_mm:g} mm",
                f"print at 100 % ({self.dpi:.2f} dpi)")


# A tag one can print and a camera can see: from 1 mm (a few printer dots per cell) to 1 m
# (at the 2400 dpi limit below, about 94 000 pixels square, the largest sheet made).
MIN_TAG_MM, MAX_TAG_MM = 1.0, 1000.0


def check_tag(family: str, tag_id: int, size_mm: float) -> None:
    """InputError unless the family is known, the id exists in it and the size is positive."""
    if family not in TAG_FAMILIES:
        raise InputError(f"unknown tag family {family!r} (choose from {', '.join(TAG_FAMILIES)})")
    n = TAG_FAMILIES[family][1]
    if not 0 <= tag_id < n:
        raise InputError(f"tag id {tag_id} does not exist in {family} (0..{n - 1})")
    if not size_mm > 0:
        raise InputError(f"tag size must be > 0 mm, got {size_mm:g}")
    if not MIN_TAG_MM <= size_mm <= MAX_TAG_MM:  # also refuses inf
        raise InputError(f"tag size must be between {MIN_TAG_MM:g} and {MAX_TAG_MM:g} mm, got {size_mm:g}")


def tag_bitmap(family: str, tag_id: int) -> np.ndarray:
    """The canonical tag, one pixel per cell, with its one-cell white border (255 / 0)."""
    import cv2

    check_tag(family, tag_id, 1.0)
    cells = TAG_FAMILIES[family][0]
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, _OPENCV_DICTS[family]))
    drawn = cv2.aruco.generateImageMarker(dictionary, tag_id, cells, borderBits=1)
    return np.pad(np.rot90(drawn, 2), 1, constant_values=255)


def make_tag_sheet(tag_id: int, size_mm: float, *, dpi: float = 300.0, family: str = "tag36h11") -> TagSheet:
    """The page for one tag whose black square is `size_mm` wide when printed at 100 %."""
    check_tag(family, tag_id, size_mm)
    if not 50.0 <= dpi <= 2400.0:
        raise InputError(f"dpi must be within 50..2400, got {dpi:g}")
    cells = TAG_FAMILIES[family][0]
    px_per_cell = max(1, round(size_mm / cells / MM_PER_INCH * dpi))
    exact_dpi = px_per_cell * cells * MM_PER_INCH / size_mm
    px_per_mm = exact_dpi / MM_PER_INCH
    tag = np.kron(tag_bitmap(family, tag_id), np.ones((px_per_cell, px_per_cell), np.uint8))
    margin = round(_MARGIN_MM * px_per_mm)
    text_px = max(10, round(_CAPTION_MM * px_per_mm))
    sheet = TagSheet(np.zeros((1, 1), np.uint8), exact_dpi, family, tag_id, size_mm, (0.0, 0.0))
    lines = [_text_image(line, text_px) for line in sheet.caption]
    gap = text_px // 2
    caption = np.full((sum(im.shape[0] for im in lines) + gap, max(im.shape[1] for im in lines)), 255, np.uint8)
    row = 0
    for im in lines:
        left = (caption.shape[1] - im.shape[1]) // 2
        caption[row:row + im.shape[0], left:left + im.shape[1]] = im
        row += im.shape[0] + gap
    width = max(tag.shape[1], caption.shape[1]) + 2 * margin
    height = margin + tag.shape[0] + margin // 2 + caption.shape[0] + margin
    page = np.full((height, width), 255, np.uint8)
    left = (width - tag.shape[1]) // 2
    page[margin:margin + tag.shape[0], left:left + tag.shape[1]] = tag
    top = margin + tag.shape[0] + margin // 2
    cleft = (width - caption.shape[1]) // 2
    page[top:top + caption.shape[0], cleft:cleft + caption.shape[1]] = caption
    # Pixel-centre coordinates: the tag spans [left - 0.5, left + n - 0.5].
    centre = (left + (tag.shape[1] - 1) / 2.0, margin + (tag.shape[0] - 1) / 2.0)
    return TagSheet(page, exact_dpi, family, tag_id, size_mm, centre)


def _text_image(text: str, height_px: int) -> np.ndarray:
    """`text` in black on white, about `height_px` tall."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=height_px)
    x0, y0, x1, y1 = font.getbbox(text)
    img = Image.new("L", (x1 - x0 + 2, y1 - y0 + 2), 255)
    ImageDraw.Draw(img).text((1 - x0, 1 - y0), text, fill=0, font=font)
    return np.asarray(img, dtype=np.uint8)


def write_tag_sheet(sheet: TagSheet, out: Path) -> Path:
    """Write the sheet as PNG (DPI in its pHYs chunk) or PDF (page size from the DPI)."""
    from PIL import Image

    suffix = out.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise InputError(f"{out}: the tag is written as .png or .pdf, not {suffix or 'no suffix'!r}")
    from flexflip_cli.files import atomic_outputs

    if out.is_dir() or not out.resolve().parent.is_dir():
        raise InputError(f"{out}: not a file in an existing directory")
    img = Image.fromarray(sheet.image)
    with atomic_outputs(out) as (tmp,):
        if suffix == ".png":
            img.save(tmp, format="PNG", dpi=(sheet.dpi, sheet.dpi))
        else:
            img.save(tmp, format="PDF", resolution=sheet.dpi)
    return out
