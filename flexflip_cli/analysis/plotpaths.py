"""Where `fit --plot` writes its figures: a directory, or Fig. 5's own file name (no matplotlib here)."""

from __future__ import annotations

from pathlib import Path

FIG5_STEM = "fig5_feasible_3d"


def figure_target(plot: Path) -> tuple[Path, str]:
    """Where `--plot PLOT` puts the figures: (their directory, Fig. 5's file stem).

    A directory (or a name without .png / .svg) holds every figure under its own name. A file
    name, `fig5.png`, is Fig. 5 as `theory --plot` takes one: fig5.png and fig5.svg, the other
    figures beside it under their own names.
    """
    plot = Path(plot)
    if plot.suffix.lower() in (".png", ".svg") and not plot.is_dir():
        return plot.parent, plot.stem
    return plot, FIG5_STEM
