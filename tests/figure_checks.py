"""Checks of written figures read back from the files: print width, font sizes, PNG size."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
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


def layout_problems(fig) -> list[str]:
    """What a reader would trip over, from matplotlib's own text extents: texts under 7 pt, texts
    beyond the figure, labels drawn in an axes that leave it or sit on one of its lines, and any
    two texts that overlap. Tick labels count only where their tick is inside the view."""
    from itertools import combinations

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.text import Text

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    ticks = set()
    hidden = set()
    for ax in fig.axes:
        for axis, (lo, hi) in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = min(lo, hi), max(lo, hi)
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                for label in (tick.label1, tick.label2):
                    ticks.add(id(label))
                    if not (lo - 1e-9 * (hi - lo) <= tick.get_loc() <= hi + 1e-9 * (hi - lo)):
                        hidden.add(id(label))
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip() and id(t) not in hidden
             and t.get_figure(root=True) is fig]
    boxes = [(t, t.get_window_extent(renderer)) for t in texts]
    problems = []
    fb = fig.bbox
    for t, b in boxes:
        if t.get_fontsize() < 7.0 - 1e-9:
            problems.append(f"{t.get_text()!r} is {t.get_fontsize():.3g} pt")
        if b.x0 < fb.x0 - 0.5 or b.y0 < fb.y0 - 0.5 or b.x1 > fb.x1 + 0.5 or b.y1 > fb.y1 + 0.5:
            problems.append(f"{t.get_text()!r} leaves the figure")
    for ax in fig.axes:
        ab = ax.get_window_extent(renderer)
        for t in ax.texts:
            if not t.get_visible() or not t.get_text().strip():
                continue
            # Labels anchored outside the axes (panel letters) are placed there on purpose.
            ux, uy = ax.transAxes.inverted().transform(t.get_transform().transform(t.get_position()))
            if not (0.0 <= ux <= 1.0 and 0.0 <= uy <= 1.0):
                continue
            b = t.get_window_extent(renderer)
            if b.x0 < ab.x0 - 0.5 or b.y0 < ab.y0 - 0.5 or b.x1 > ab.x1 + 0.5 or b.y1 > ab.y1 + 0.5:
                problems.append(f"{t.get_text()!r} leaves its axes")
            for line in ax.lines:
                xy = line.get_transform().transform(line.get_xydata())
                if len(xy) > 1:  # a drawn line, densified so that a segment through a label is seen
                    t_ = np.linspace(0.0, 1.0, 8)[:, None]
                    xy = (xy[:-1, None, :] * (1 - t_[None]) + xy[1:, None, :] * t_[None]).reshape(-1, 2)
                inside = (xy[:, 0] > b.x0) & (xy[:, 0] < b.x1) & (xy[:, 1] > b.y0) & (xy[:, 1] < b.y1)
                if inside.any():
                    problems.append(f"{t.get_text()!r} is covered by a line")
                    break
    for (t1, b1), (t2, b2) in combinations(boxes, 2):
        # Shrunk by half a pixel: texts that only touch do not overlap.
        if (min(b1.x1, b2.x1) - max(b1.x0, b2.x0) > 1.0) and (min(b1.y1, b2.y1) - max(b1.y0, b2.y0) > 1.0):
            problems.append(f"{t1.get_text()!r} overlaps {t2.get_text()!r}")
    return problems
