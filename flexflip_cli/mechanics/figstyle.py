"""Print sizes for the mechanics figures: one column 3.5 in, two columns 7.2 in, fonts ≥ 7 pt.

Figures are matplotlib.figure.Figure objects (never pyplot), saved as PNG and SVG side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

WIDTHS_IN: dict[str, float] = {"single": 3.5, "double": 7.2}
# Every text in a figure is at least this size at print width (journals ask for 6–8 pt).
MIN_FONT_PT = 7.0
STYLE: dict[str, Any] = {
    "font.size": 8.0, "axes.labelsize": 8.0, "axes.titlesize": 8.0, "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0, "legend.fontsize": 7.0, "figure.titlesize": 8.0, "lines.linewidth": 1.0,
    "axes.linewidth": 0.6, "svg.fonttype": "none",
}


def new_figure(width: str, aspect: float) -> Any:
    """A Figure `width` ('single' or 'double') wide and aspect × that high, in the print style."""
    import matplotlib
    from matplotlib.figure import Figure

    matplotlib.rcParams.update(STYLE)
    w = WIDTHS_IN[width]
    return Figure(figsize=(w, w * aspect), layout="constrained")


def panel_label(ax: Any, label: str) -> None:
    """(a), (b), ... in bold at the panel's top left, outside the axes."""
    ax.text(-0.02, 1.02, f"({label})", transform=ax.transAxes, ha="right", va="bottom", fontweight="bold",
            fontsize=STYLE["font.size"])


def figure_paths(path: Path) -> tuple[Path, Path]:
    """The PNG and SVG written for --plot PATH (PATH's suffix is replaced)."""
    return path.with_suffix(".png"), path.with_suffix(".svg")


def save(fig: Any, path: Path) -> tuple[Path, Path]:
    """Write the figure as PNG (300 dpi) and SVG next to each other, both whole or neither (a full
    disk or an interrupt leaves no partial file); returns both paths."""
    from flexflip_cli.files import atomic_outputs

    png, svg = figure_paths(path)
    with atomic_outputs(png, svg) as (tmp_png, tmp_svg):
        fig.savefig(tmp_png, dpi=300, format="png")
        fig.set_layout_engine("none")  # the SVG at the PNG's layout, not laid out again
        fig.savefig(tmp_svg, format="svg")
    return png, svg
