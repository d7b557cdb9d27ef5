"""Energy / friction maps (Fig. 3a, 3b) and finger #2 tip paths on the law (Fig. 6)."""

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


def plot_map(grid: ElasticaGrid, path: Path, view: str = "least", width: str = "double") -> tuple[Path, Path]:
    """Fig. 3a / 3b as PNG and SVG (see `map_figure`)."""
    from flexflip_cli.mechanics.figstyle import save

    return save(map_figure(grid, view, width), path)


def map_figure(grid: ElasticaGrid, view: str = "least", width: str = "double",
               shapes_at: tuple[tuple[float, float], ...] = ((0.9, 0.05), (0.7, 0.15), (0.5, 0.2), (0.3, 0.05))):
    """Fig. 3a (energy) and 3b (μ_min) with branch boundaries, the reachable area and a few shapes."""
    from flexflip_cli.mechanics.elastica import solve_point
    from flexflip_cli.mechanics.figstyle import new_figure, panel_label

    energy, mu, label = map_values(grid, view)
    reachable = np.isfinite(energy)
    stacked = width == "single"
    fig = new_figure(width, 1.1 if stacked else 0.3)
    axes = fig.subplots(2, 1) if stacked else fig.subplots(1, 2)
    # A strip pulled taut near the rim stores energy without bound; the 95th percentile keeps the
    # colours for the region where the strip is flexed (the rim saturates, as in the paper's figure).
    e_max = float(np.nanpercentile(energy, 95)) if reachable.any() else 1.0
    names = {"least": "least-energy shape", "s-from-flat": "S followed from flat"}
    for ax, data, title, vmax, letter in ((axes[0], energy, "Flexural energy (R_f/L)", e_max, "a"),
                                          (axes[1], mu, "Min. friction coefficient", 2.0, "b")):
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
        ax.set_xlabel("X / L")
        ax.set_ylabel("Z / L")
        # A colour bar exactly the axes' height, beside it.
        cax = ax.inset_axes([1.03, 0.0, 0.035, 1.0])
        fig.colorbar(im, cax=cax, extend="max", label=title)
        panel_label(ax, letter)
    fig.suptitle(f"{names[view]} (dashed: branch boundaries)")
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


def plot_paths(cfg: MechanicsConfig, paths: list[LawPath], path: Path, width: str = "single") -> tuple[Path, Path]:
    """Fig. 6 as PNG and SVG (see `paths_figure`)."""
    from flexflip_cli.mechanics.figstyle import save

    return save(paths_figure(cfg, paths, width), path)


def paths_figure(cfg: MechanicsConfig, paths: list[LawPath], width: str = "single"):
    """Fig. 6 in the paper's orientation: finger #1 at the origin, the strip to its right, so the
    tip of finger #2 moves left as it flexes the strip and the energy rises; labelled paths and
    configurations over the dimensional energy map (least-energy shape), the reachable area grey."""
    from flexflip_cli.mechanics.figstyle import new_figure

    ell = cfg.flexed_length_mm
    # Horizontal displacement from finger #1 (mm): h = ℓ − X_S, where X_S runs from the strip's tip.
    hs = [ell - lp.path.x_mm for lp in paths]
    h_cfg = [ell - lp.x_mm for lp in paths]
    top = max(max(lp.z_mm for lp in paths), float(max(np.max(lp.path.z_mm) for lp in paths))) + 8.0
    h_lo = min(0.0, float(min(np.min(h) for h in hs))) - 5.0
    h_hi = max(ell, float(max(np.max(h) for h in hs))) + 5.0
    xs = np.linspace(h_lo, h_hi, 241)
    zs = np.linspace(0.0, top, int(max(61, top / (h_hi - h_lo) * 241)))
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    g = solve_grid(xx / ell, zz / ell)
    e = g.energy * cfg.rigidity_n_mm2 / ell
    reachable = np.isfinite(e)
    fig = new_figure(width, 0.8)
    ax = fig.add_subplot()
    _shade_reachable(ax, ell)
    vmax = float(np.nanpercentile(e, 95)) if reachable.any() else 1.0
    im = ax.pcolormesh(xx, zz, np.where(reachable, e, np.nan), cmap="viridis", vmin=0.0, vmax=vmax,
                       shading="nearest", rasterized=True, zorder=1)
    _boundaries(ax, xx, zz, g.branch_code.astype(float), reachable)
    for i, (lp, h, hc) in enumerate(zip(paths, hs, h_cfg), start=1):
        # Before it first touches the table the tip is not on the strip (beyond its reach): dashed.
        first = int(np.argmax(lp.path.z_mm <= 0.0)) if np.any(lp.path.z_mm <= 0.0) else h.size - 1
        ax.plot(h[: first + 1], lp.path.z_mm[: first + 1], color="red", lw=0.7, ls=(0, (2, 1.5)), zorder=3)
        ax.plot(h[first:], lp.path.z_mm[first:], color="red", lw=1.0, zorder=3)
        ax.plot([hc], [lp.z_mm], "o", color="red", ms=2.5, zorder=3)
        if i in (1, len(paths)):
            ax.annotate(f"config. {i}: ({lp.x_mm:g}, {lp.z_mm:g})", (hc, lp.z_mm), xytext=(5, -2 if i == 1 else 2),
                        textcoords="offset points", fontsize=7, color="black", va="center", zorder=4)
            ax.annotate(f"path {i}", (h[-1], lp.path.z_mm[-1]), xytext=(-4, 6 if i == len(paths) else -8),
                        textcoords="offset points", fontsize=7, color="red", ha="right", zorder=4)
    ax.annotate("finger #2 tip at 0 MPa", (hs[0][0], paths[0].path.z_mm[0]), xytext=(2, 8), textcoords="offset points",
                fontsize=7, ha="right", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlim(h_lo, h_hi)
    ax.set_ylim(0.0, top)
    ax.set_xlabel("Horizontal displacement from finger #1 (mm)")
    ax.set_ylabel("Vertical displacement (mm)")
    cax = ax.inset_axes([1.03, 0.0, 0.035, 1.0])
    fig.colorbar(im, cax=cax, extend="max", label="Flexural energy (N·mm)")
    return fig
