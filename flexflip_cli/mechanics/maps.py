"""Energy / friction maps (Fig. 3a, 3b) and finger #2 tip paths on the law (the paper's Fig. 7)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexflip_cli.mechanics.elastica import ElasticaGrid, solve_grid
from flexflip_cli.mechanics.finger import TipPath, tip_path
from flexflip_cli.mechanics.simulator import MechanicsConfig

LAW_SLOPE, LAW_INTERCEPT = -0.90, 120.5  # the paper's θ̂ = −0.90 z + 120.5 (deg, mm)


def compute_map(nx: int, nz: int) -> ElasticaGrid:
    """Elastica over X ∈ [−1, 1] (nx points), Z ∈ [0, 1] (nz points), units of L."""
    x, z = np.meshgrid(np.linspace(-1.0, 1.0, nx), np.linspace(0.0, 1.0, nz), indexing="ij")
    return solve_grid(x, z)


def write_map_csv(grid: ElasticaGrid, path: Path) -> None:
    """One row per grid point: x, z, branch, energy, fx, fz, force, mu_min, tip_angle_deg, ..."""
    import pandas as pd

    cols = {"x": grid.x, "z": grid.z, "branch": grid.branch, "energy": grid.energy, "fx": grid.fx,
            "fz": grid.fz, "force": grid.force, "mu_min": grid.mu_min, "tip_angle_deg": grid.tip_angle_deg,
            "above_table": grid.above_table, "lift_off": grid.lift_off, "s_energy": grid.s_energy,
            "s_force": grid.s_force, "s_mu_min": grid.s_mu_min}
    pd.DataFrame({k: np.ravel(v) for k, v in cols.items()}).to_csv(path, index=False)


VIEWS: tuple[str, ...] = ("least", "s-from-flat")


def map_values(grid: ElasticaGrid, view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Energy, μ_min and the branch label drawn for a view: the least-energy admissible shape
    ('least'), or the S followed from flat where it reaches and the least-energy one elsewhere
    ('s-from-flat', the paper's Fig. 3a). The label is a branch code, the S from flat coded −1."""
    if view == "least":
        return grid.energy, grid.mu_min, grid.branch_code.astype(float)
    has_s = np.isfinite(grid.s_energy)
    return (np.where(has_s, grid.s_energy, grid.energy), np.where(has_s, grid.s_mu_min, grid.mu_min),
            np.where(has_s, -1.0, grid.branch_code))


def _boundaries(ax, x: np.ndarray, z: np.ndarray, label: np.ndarray, reachable: np.ndarray) -> None:
    """Lines where the drawn branch changes (each label's region outlined at level ½)."""
    for code in np.unique(label[reachable]):
        inside = np.where(reachable, (label == code).astype(float), np.nan)
        if 0.0 < np.nanmean(inside) < 1.0:
            ax.contour(x, z, inside, levels=[0.5], colors="white", linewidths=0.6, linestyles="--")


def _shade_reachable(ax, radius: float = 1.0, centre: tuple[float, float] = (0.0, 0.0)) -> None:
    """The reachable half disc in grey under the map, its rim drawn (the paper's grey area)."""
    from matplotlib.patches import Wedge

    ax.add_patch(Wedge(centre, radius, 0.0, 180.0, facecolor="0.82", edgecolor="0.35", lw=0.6, zorder=0))


def plot_map(grid: ElasticaGrid, path: Path, view: str = "s-from-flat", width: str = "double") -> tuple[Path, Path]:
    """Fig. 3a / 3b as PNG and SVG (see `map_figure`)."""
    from flexflip_cli.mechanics.figstyle import save

    return save(map_figure(grid, view, width), path)


def _line_legend(fig, handles: list, ncols: int = 2) -> None:
    """A legend for every line style and marker, below the axes (it covers nothing drawn), on a
    dark ground so that the white lines of the map show."""
    fig.legend(handles=handles, loc="outside lower center", ncols=ncols, frameon=True, facecolor="0.3",
               edgecolor="none", labelcolor="white", framealpha=1.0, handlelength=2.2, columnspacing=1.2)


def map_figure(grid: ElasticaGrid, view: str = "s-from-flat", width: str = "double",
               shapes_at: tuple[tuple[float, float], ...] = ((0.9, 0.05), (0.7, 0.15), (0.5, 0.2), (0.3, 0.05))):
    """Fig. 3a (energy) and 3b (μ_min) with branch boundaries, the reachable area and a few shapes.

    The default view is the map the simulator judges with (the S followed from flat where it
    reaches, the least-energy shape elsewhere); `view="least"` draws the least-energy shape.
    """
    from matplotlib.lines import Line2D

    from flexflip_cli.mechanics.elastica import solve_point
    from flexflip_cli.mechanics.figstyle import new_figure, panel_label

    energy, mu, label = map_values(grid, view)
    reachable = np.isfinite(energy)
    stacked = width == "single"
    fig = new_figure(width, 1.3 if stacked else 0.33)
    axes = fig.subplots(2, 1) if stacked else fig.subplots(1, 2)
    # A strip pulled taut near the rim stores energy without bound; the 95th percentile keeps the
    # colours for the region where the strip is flexed (the rim saturates, as in the paper's figure).
    e_max = float(np.nanpercentile(energy, 95)) if reachable.any() else 1.0
    names = {"least": "least-energy shape", "s-from-flat": "S followed from flat where it reaches (the simulator's map)"}
    # The colour bars' mathematical labels at 10 pt: their subscripts (0.7 of the size) stay at 7 pt.
    for ax, data, title, vmax, letter, what in (
            (axes[0], energy, r"$U$ ($R_f/L$)", e_max, "a", "flexural energy U"),
            (axes[1], mu, r"$\mu_{\rm min}$", 2.0, "b", "min. friction coefficient at finger #2")):
        ax.set_title(what)
        _shade_reachable(ax)
        im = ax.pcolormesh(grid.x, grid.z, np.where(reachable, data, np.nan), cmap="viridis", vmin=0.0, vmax=vmax,
                           shading="nearest", rasterized=True, zorder=1)
        _boundaries(ax, grid.x, grid.z, label, reachable)
        for x, z in shapes_at:
            sol = solve_point(x, z)
            shape = sol.s_shape(200) if view == "s-from-flat" and sol.s_branch is not None else sol.shape(200)
            ax.plot(*shape, color="white", lw=0.9, zorder=3)
            ax.plot([x], [z], "o", color="white", ms=2, zorder=3)
        ax.set_aspect("equal")
        ax.set_xlim(grid.x.min(), grid.x.max())
        ax.set_ylim(grid.z.min(), grid.z.max() * 1.02)
        ax.set_xlabel("$X / L$")
        ax.set_ylabel("$Z / L$")
        # A colour bar exactly the axes' height, beside it.
        cax = ax.inset_axes([1.03, 0.0, 0.035, 1.0])
        fig.colorbar(im, cax=cax, extend="max").set_label(title, fontsize=10.0)
        panel_label(ax, letter)
    fig.suptitle(names[view])
    _line_legend(fig, [Line2D([], [], color="white", lw=0.9, marker="o", ms=2, markevery=[1],
                              label="strip shape (dot: finger #2)"),
                       Line2D([], [], color="white", lw=0.6, ls="--", label="branch boundary")])
    return fig


@dataclass(frozen=True)
class LawPath:
    """Finger #2's tip path (mm, strip frame) for one configuration on the law."""

    x_mm: float
    z_mm: float
    theta_deg: float
    path: TipPath

    @property
    def table_mm(self) -> float:
        """Length of the flat (table) section of the path."""
        on = self.path.z_nominal_mm <= 0.0
        return float(np.ptp(self.path.x_mm[on])) if on.any() else 0.0

    @property
    def min_z_nominal_mm(self) -> float:
        return float(np.min(self.path.z_nominal_mm))


def law_paths(cfg: MechanicsConfig, x_mm: float = 60.0, z_values_mm: tuple[float, ...] = (122.0, 124.0, 126.0, 128.0, 130.0)) -> list[LawPath]:
    """Tip paths for (x, z, θ̂(z)) as p2 rises to the profile's flex pressure (paper: configs 1–5)."""
    return [LawPath(x_mm, z, LAW_SLOPE * z + LAW_INTERCEPT,
                    tip_path(cfg.finger, x_mm, z, LAW_SLOPE * z + LAW_INTERCEPT, cfg.p2_mpa)) for z in z_values_mm]


def plot_paths(cfg: MechanicsConfig, paths: list[LawPath], path: Path, width: str = "single",
               view: str = "s-from-flat") -> tuple[Path, Path]:
    """The paths figure (the paper's Fig. 7) as PNG and SVG (see `paths_figure`)."""
    from flexflip_cli.mechanics.figstyle import save

    return save(paths_figure(cfg, paths, width, view), path)


def paths_figure(cfg: MechanicsConfig, paths: list[LawPath], width: str = "single", view: str = "s-from-flat"):
    """Fig. 7 of the paper (its paths figure) in the paper's orientation: finger #1 at the origin,
    the strip to its right, so the tip of finger #2 moves left as it flexes the strip and the energy
    rises; numbered paths and the hand configurations over the dimensional energy map of `view`
    (by default the simulator's: the S followed from flat where it reaches), the reachable area grey."""
    from matplotlib.lines import Line2D

    from flexflip_cli.mechanics.figstyle import new_figure

    ell = cfg.flexed_length_mm
    # Horizontal displacement from finger #1 (mm): h = ℓ − X_S, where X_S runs from the strip's tip.
    hs = [ell - lp.path.x_mm for lp in paths]
    h_cfg = [ell - lp.x_mm for lp in paths]
    top = max(ell, max(lp.z_mm for lp in paths), float(max(np.max(lp.path.z_mm) for lp in paths))) + 4.0
    h_lo = min(0.0, float(min(np.min(h) for h in hs))) - 5.0
    h_hi = max(ell, float(max(np.max(h) for h in hs))) + 5.0
    xs = np.linspace(h_lo, h_hi, 181)
    zs = np.linspace(0.0, top, int(max(46, top / (h_hi - h_lo) * 181)))
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    g = solve_grid(xx / ell, zz / ell)
    energy, _, label = map_values(g, view)
    e = energy * cfg.rigidity_n_mm2 / ell
    reachable = np.isfinite(e)
    # The axes' own aspect (equal scales) with room for the labels, the colour bar and the legend.
    fig = new_figure(width, top / (h_hi - h_lo) * (0.78 if width == "single" else 0.8) + (0.34 if width == "single" else 0.16))
    ax = fig.add_subplot()
    _shade_reachable(ax, ell)
    vmax = float(np.nanpercentile(e, 95)) if reachable.any() else 1.0
    im = ax.pcolormesh(xx, zz, np.where(reachable, e, np.nan), cmap="viridis", vmin=0.0, vmax=vmax,
                       shading="nearest", rasterized=True, zorder=1)
    _boundaries(ax, xx, zz, label, reachable)
    ends = []
    for lp, h in zip(paths, hs):
        # Before it first touches the table the tip is not on the strip (beyond its reach): dashed.
        first = int(np.argmax(lp.path.z_mm <= 0.0)) if np.any(lp.path.z_mm <= 0.0) else h.size - 1
        ax.plot(h[: first + 1], lp.path.z_mm[: first + 1], color="red", lw=0.7, ls=(0, (2, 1.5)), zorder=3)
        ax.plot(h[first:], lp.path.z_mm[first:], color="red", lw=1.0, zorder=3)
        ends.append((float(h[-1]), float(lp.path.z_mm[-1])))
    ax.plot(h_cfg, [lp.z_mm for lp in paths], "o", color="red", mfc="white", mew=0.6, ms=2.2, zorder=4)
    ax.plot([h[0] for h in hs], [lp.path.z_mm[0] for lp in paths], "s", color="red", ms=2.2, zorder=4)
    # Numbers at the ends of the first and last path, on the side away from the others.
    order = np.argsort([z for _, z in ends])
    for rank, i in ((0, int(order[0])), (len(paths) - 1, int(order[-1]))):
        above = rank == len(paths) - 1
        ax.annotate(f"{i + 1}", ends[i], xytext=(-2 if above else 3, 3 if above else -3), textcoords="offset points",
                    fontsize=7, color="red", ha="right" if above else "left", va="bottom" if above else "top", zorder=4)
    zs_cfg = [lp.z_mm for lp in paths]
    ax.annotate(f"configs. 1–{len(paths)}: x = {paths[0].x_mm:g} mm,\nz = {min(zs_cfg):g}–{max(zs_cfg):g} mm",
                (h_cfg[-1], max(zs_cfg)), xytext=(6, -2), textcoords="offset points", fontsize=7, va="top", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlim(h_lo, h_hi)
    ax.set_ylim(0.0, top)
    ax.set_xlabel("Horizontal displacement from finger #1 (mm)")
    ax.set_ylabel("Vertical displacement (mm)")
    cax = ax.inset_axes([1.03, 0.0, 0.035, 1.0])
    fig.colorbar(im, cax=cax, extend="max", label="Flexural energy (N·mm)")
    handles = [Line2D([], [], color="red", lw=0.7, ls=(0, (2, 1.5)), label="finger #2 tip, before the table"),
               Line2D([], [], color="red", lw=1.0, label="tip on the table / strip (paths 1–5)"),
               Line2D([], [], color="red", ls="none", marker="s", ms=2.2, label="finger #2 tip at 0 MPa"),
               Line2D([], [], color="red", ls="none", marker="o", mfc="white", mew=0.6, ms=2.2, label="hand configuration"),
               Line2D([], [], color="white", lw=0.6, ls="--", label="branch boundary")]
    _line_legend(fig, handles, ncols=1 if width == "single" else 2)
    return fig
