"""The sweep's figures: Fig. 5 (feasible configurations and the law), rate maps, feasible count."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
# Figures are built on matplotlib.figure.Figure, never pyplot: saving then renders with Agg
# (PNG) or the SVG backend, needs no display and leaves the process's backend untouched.
from matplotlib.figure import Figure

from flexflip_cli.analysis.intervals import config_rates
from flexflip_cli.analysis.law import LawFit
from flexflip_cli.analysis.plotpaths import figure_target

FORMATS: tuple[str, ...] = ("png", "svg")
def _save(fig: Figure, paths: list[Path]) -> None:
    for path in paths:
        # No timestamp in the SVG so the same data gives the same file.
        metadata = {"Date": None} if path.suffix == ".svg" else None
        fig.savefig(path, dpi=120, metadata=metadata)
        # The next format at this one's layout: laying the figure out again is most of a save.
        fig.set_layout_engine("none")


def _law_label(fit: LawFit) -> str:
    return (f"{fit.method}: θ̂ = {fit.slope_deg_per_mm:.2f} z + {fit.intercept_deg:.1f}"
            f"  (R² {fit.r2:.2f})")


def _law_z_inside(fit: LawFit) -> np.ndarray | None:
    """The z range (mm) of the tested box over which θ̂(z) stays inside the tested θ range."""
    z_lo, z_hi = fit.z_range_mm
    t_lo, t_hi = fit.theta_range_deg
    a = fit.slope_deg_per_mm
    if a != 0.0 and math.isfinite(a):
        ends = sorted(((t_lo - fit.intercept_deg) / a, (t_hi - fit.intercept_deg) / a))
        z_lo, z_hi = max(z_lo, ends[0]), min(z_hi, ends[1])
    elif not t_lo <= fit.intercept_deg <= t_hi:
        return None
    return np.array([z_lo, z_hi]) if z_lo < z_hi else None


def figure_feasible_3d(rates: pd.DataFrame, fit: LawFit) -> Figure:
    """The paper's Fig. 5: configurations with rate ≥ threshold, with the law as a plane."""
    fig = Figure(figsize=(7.0, 5.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    feasible = rates[rates["rate"] >= fit.threshold]
    scatter = ax.scatter(feasible["x_mm"], feasible["z_mm"], feasible["theta_deg"],
                         c=feasible["rate"], cmap="viridis", vmin=fit.threshold, vmax=1.0,
                         s=14, depthshade=False)
    xs = np.linspace(rates["x_mm"].min(), rates["x_mm"].max(), 2)
    zs = _law_z_inside(fit)
    if zs is not None:
        # The law plane only where it lies inside the tested (z, θ) box.
        xx, zz = np.meshgrid(xs, zs)
        ax.plot_surface(xx, zz, fit.theta_hat_deg(zz), color="tab:red", alpha=0.25, linewidth=0)
        lo, hi = fit.x_interval_mm
        if math.isfinite(lo):
            for i, x in enumerate((lo, hi)):
                ax.plot([x, x], list(zs), list(fit.theta_hat_deg(zs)), color="tab:red", lw=1.5,
                        label=f"optimal x interval {lo:g}–{hi:g} mm" if i == 0 else None)
            ax.legend(loc="upper left", fontsize=8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_zlabel("θ (deg)")
    if xs[0] < xs[1]:
        ax.set_xlim(*xs)
    if fit.z_range_mm[0] < fit.z_range_mm[1]:
        ax.set_ylim(*fit.z_range_mm)
    ax.set_zlim(*fit.theta_range_deg)
    ax.set_title(f"Feasible configurations (rate ≥ {fit.threshold:g}): {len(feasible)} of {len(rates)}, "
                 f"n = {fit.n_trials} trials\n" + _law_label(fit), fontsize=9)
    fig.colorbar(scatter, ax=ax, shrink=0.6, label="success rate")
    return fig


def figure_rate_per_x(rates: pd.DataFrame, fit: LawFit) -> Figure:
    """One panel per x: success rate over (z, θ), the law drawn, the x interval marked."""
    xs = np.unique(rates["x_mm"])
    n_cols = min(4, xs.size)
    n_rows = math.ceil(xs.size / n_cols)
    fig = Figure(figsize=(3.2 * n_cols, 2.8 * n_rows + 0.4), layout="constrained")
    axes = fig.subplots(n_rows, n_cols, squeeze=False, sharex=True, sharey=True)
    zs = np.unique(rates["z_mm"])
    ts = np.unique(rates["theta_deg"])
    image = None
    x_lo, x_hi = fit.x_interval_mm
    for ax, x in zip(axes.flat, xs):
        panel = rates[rates["x_mm"] == x].pivot_table(index="theta_deg", columns="z_mm",
                                                      values="rate").reindex(index=ts, columns=zs)
        image = ax.pcolormesh(_edges(zs), _edges(ts), panel.to_numpy(), cmap="viridis",
                              vmin=0.0, vmax=1.0, shading="flat")
        ax.plot(zs, fit.theta_hat_deg(zs), color="tab:red", lw=1.5)
        inside = x_lo <= x <= x_hi
        ax.set_title(f"x = {x:g} mm" + ("  (in interval)" if inside else ""), fontsize=9,
                     color="tab:red" if inside else "black")
        ax.set_ylim(ts.min() - 0.5, ts.max() + 0.5)
    for ax in axes.flat[xs.size:]:
        ax.set_axis_off()
    for ax in axes[-1]:
        ax.set_xlabel("z (mm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("θ (deg)")
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label="success rate")
    fig.suptitle(_law_label(fit), fontsize=10)
    return fig


def figure_feasible_per_x(fit: LawFit) -> Figure:
    """Feasible configurations per x with the chosen interval and the fraction-of-best line."""
    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    xs = np.array([x for x, _ in fit.feasible_per_x])
    counts = np.array([c for _, c in fit.feasible_per_x])
    step = float(np.min(np.diff(xs))) if xs.size > 1 else 10.0
    ax.bar(xs, counts, width=0.7 * step, color="tab:blue")
    if math.isfinite(fit.x_interval_mm[0]):
        lo, hi = fit.x_interval_mm
        ax.axvspan(lo - 0.45 * step, hi + 0.45 * step, color="tab:red", alpha=0.15,
                   label=f"x interval {lo:g}–{hi:g} mm")
        ax.axhline(fit.x_fraction * counts.max(), color="tab:red", ls="--", lw=1,
                   label=f"{fit.x_fraction:g} × best")
        ax.legend(fontsize=8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("feasible (z, θ) configurations")
    ax.set_xticks(xs)
    ax.set_title(f"Feasible count per x ({fit.method})", fontsize=10)
    return fig


def _edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges around sorted grid centres (for pcolormesh)."""
    if centres.size == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    mids = (centres[1:] + centres[:-1]) / 2.0
    return np.concatenate([[2 * centres[0] - mids[0]], mids, [2 * centres[-1] - mids[-1]]])


def write_figures(df: pd.DataFrame, fit: LawFit, out: Path) -> list[Path]:
    """Write the three figures as PNG and SVG into the directory out (created), or Fig. 5 at the
    file name out and the others beside it (figure_target); returns the paths.

    All six files appear together or none do (a full disk leaves no partial figure)."""
    from flexflip_cli.files import atomic_outputs, storage_error

    out_dir, fig5_stem = figure_target(out)
    made = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise storage_error(exc, str(out_dir)) from None
    rates = config_rates(df)
    figures = ((fig5_stem, lambda: figure_feasible_3d(rates, fit)),
               ("rate_per_x", lambda: figure_rate_per_x(rates, fit)),
               ("feasible_per_x", lambda: figure_feasible_per_x(fit)))
    paths = [out_dir / f"{stem}.{fmt}" for stem, _ in figures for fmt in FORMATS]
    try:
        with atomic_outputs(*paths) as temps:
            for i, (_, build) in enumerate(figures):
                _save(build(), temps[i * len(FORMATS):(i + 1) * len(FORMATS)])
    except BaseException:
        if made:
            try:
                out_dir.rmdir()
            except OSError:
                pass
        raise
    return paths
