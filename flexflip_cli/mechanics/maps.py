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


def plot_map(grid: ElasticaGrid, path: Path, shapes_at: tuple[tuple[float, float], ...] = ((0.9, 0.05), (0.7, 0.15), (0.5, 0.2), (0.3, 0.05))) -> None:
    """Fig. 3a (energy, the S from flat where it exists) and 3b (μ_min), with a few shapes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flexflip_cli.mechanics.elastica import solve_point

    energy = np.where(np.isfinite(grid.s_energy), grid.s_energy, grid.energy)
    mu = np.where(np.isfinite(grid.s_mu_min), grid.s_mu_min, grid.mu_min)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    extent = (grid.x.min(), grid.x.max(), grid.z.min(), grid.z.max())
    # A strip pulled taut near the rim stores energy without bound; the 95th percentile keeps the
    # colours for the region where the strip is flexed (the rim saturates, as in the paper's figure).
    e_max = float(np.nanpercentile(energy, 95)) if np.isfinite(energy).any() else None
    for ax, data, label, vmax in ((axes[0], energy, "Flexural energy (R_f / L)", e_max), (axes[1], mu, "Minimum friction coefficient", 2.0)):
        im = ax.imshow(data.T, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=vmax, aspect="equal")
        fig.colorbar(im, ax=ax, label=label, extend="max")
        t = np.linspace(0, np.pi, 200)
        ax.plot(np.cos(t), np.sin(t), color="0.5", lw=0.8)
        for x, z in shapes_at:
            sol = solve_point(x, z)
            sx, sz = sol.s_shape(200) or sol.shape(200)
            ax.plot(sx, sz, color="white", lw=1.2)
        ax.set_xlabel("X / L")
        ax.set_ylabel("Z / L")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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


def plot_paths(cfg: MechanicsConfig, paths: list[LawPath], path: Path) -> None:
    """Fig. 6: tip paths over the dimensional energy map (flexed length from the profile)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ell = cfg.flexed_length_mm
    # Plot in the strip frame S: finger #1 holds the strip at X = ℓ; elastica X = (ℓ − X_S) / ℓ.
    xs = np.linspace(-0.2 * ell, ell, 121)
    zs = np.linspace(0.0, 0.8 * ell, 81)
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    g = solve_grid((ell - xx) / ell, zz / ell)
    e = np.where(np.isfinite(g.s_energy), g.s_energy, g.energy) * cfg.rigidity_n_mm2 / ell
    fig, ax = plt.subplots(figsize=(7, 5))
    im = ax.imshow(e.T, origin="lower", extent=(xs[0], xs[-1], zs[0], zs[-1]), cmap="viridis", aspect="equal")
    fig.colorbar(im, ax=ax, label="Flexural energy (N·mm)")
    for lp in paths:
        ax.plot(lp.path.x_mm, lp.path.z_mm, color="red", lw=1.2)
        ax.plot([lp.x_mm], [lp.z_mm], "o", color="red", ms=3)
    ax.set_xlabel("X in the strip frame (mm, tip at 0)")
    ax.set_ylabel("Z (mm)")
    ax.set_ylim(0, max(zs[-1], max(lp.z_mm for lp in paths) + 5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
