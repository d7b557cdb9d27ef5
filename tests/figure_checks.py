"""Checks of written figures read back from the files: print width, font sizes, PNG size."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

from PIL import Image


def svg_width_in(svg: Path) -> float:
    """Width of an SVG in inches (matplotlib writes it in pt)."""
    w = ET.parse(svg).getroot().get("width", "")
    m = re.fullmatch(r"([0-9.]+)pt", w)
    assert m, f"unexpected SVG width {w!r}"
    return float(m.group(1)) / 72.0


def svg_font_sizes_pt(svg: Path) -> list[float]:
    """Every font size used by a text element (SVG user units are pt at matplotlib's 72 per inch)."""
    text = svg.read_text()
    sizes = [float(v) for v in re.findall(r"font(?:-size)?:\s*(?:[a-z]+\s+)*([0-9.]+)px", text)]
    return sizes


def svg_texts(svg: Path) -> list[str]:
    """The strings of the SVG's text elements (fonts kept as text, svg.fonttype = none)."""
    root = ET.parse(svg).getroot()
    return ["".join(t.itertext()).strip() for t in root.iter("{http://www.w3.org/2000/svg}text")]


def png_size_px(png: Path) -> tuple[int, int]:
    with Image.open(png) as im:
        return im.size
