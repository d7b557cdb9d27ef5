"""An adaptive run's figures: where the trials went (by batch), and the half-widths against trials."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from flexflip_cli.analysis.figures import FORMATS, _save


def figure_trials_by_batch(df: pd.DataFrame, decisions: list[dict[str, Any]]) -> Figure:
    """One panel per x: each tested (z, θ), coloured by the batch that first chose it, sized by trials."""
    xs = np.unique(df["x_mm"])
    cols = min(4, xs.size)
    rows = int(np.ceil(xs.size / cols))
    fig = Figure(figsize=(3.0 * cols + 1.0, 2.6 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
    grouped = (df.groupby(["x_mm", "z_mm", "theta_deg"])
               .agg(batch=("batch", "min"), n=("batch", "size")).reset_index())
    last_batch = max(int(grouped["batch"].max()), 1)
    law = next((d["law"] for d in reversed(decisions) if d.get("law")), None)
    zs = np.linspace(df["z_mm"].min(), df["z_mm"].max(), 2)
    scatter = None
    for ax, x in zip(axes.flat, xs):
        g = grouped[grouped["x_mm"] == x]
        scatter = ax.scatter(g["z_mm"], g["theta_deg"], c=g["batch"], s=8 + 10 * g["n"], cmap="viridis",
                             vmin=0, vmax=last_batch, edgecolors="none", alpha=0.85)
        if law:
            ax.plot(zs, law["slope_deg_per_mm"] * zs + law["intercept_deg"], color="tab:red", lw=1)
        ax.set_title(f"x = {x:g} mm ({int(g['n'].sum())} trials)", fontsize=9)
    for ax in axes.flat[xs.size:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("z (mm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("θ (deg)")
    if scatter is not None:
        fig.colorbar(scatter, ax=axes, label="batch", shrink=0.8)
    fig.suptitle("Where the adaptive design put its trials (colour: batch; size: trials; line: final law)",
                 fontsize=10)
    return fig


def figure_half_widths(decisions: list[dict[str, Any]]) -> Figure:
    """The 95 % half-widths of the slope and of θ̂ at mid-z, and P(x interval), against trials used."""
    pts = [d for d in decisions if d.get("law")]
    n = np.array([d["law"]["n_trials"] for d in pts])
    fig = Figure(figsize=(9.0, 3.2), layout="constrained")
    axes = fig.subplots(1, 3)
    panels = (("slope_half_width", "slope", "slope ± (deg/mm)"), ("theta_half_width", "theta", "θ̂(mid-z) ± (deg)"),
              ("p_interval", "p_interval", "P(reported x interval)"))
    for ax, (key, target_key, label) in zip(axes, panels):
        ax.plot(n, [d["law"][key] for d in pts], marker="o", ms=3, color="tab:blue")
        target = pts[-1].get("targets", {}).get(target_key) if pts else None
        if target is not None:
            ax.axhline(target, color="tab:red", ls="--", lw=1, label=f"target {target:g}")
            ax.legend(fontsize=8)
        if key != "p_interval":
            ax.set_yscale("log")
        ax.set_xlabel("judged trials")
        ax.set_ylabel(label)
    fig.suptitle("Adaptive design: posterior 95 % half-widths and P(interval) against trials used", fontsize=10)
    return fig


def write_adaptive_figures(df: pd.DataFrame, decisions: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """The two adaptive figures (PNG, SVG) in out_dir; nothing for a grid sweep."""
    if not decisions or "batch" not in df.columns or df["batch"].isna().all():
        return []
    from flexflip_cli.files import atomic_outputs, storage_error

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise storage_error(exc, str(out_dir)) from None
    df = df[df["batch"].notna()]
    figures = (("adaptive_trials_by_batch", lambda: figure_trials_by_batch(df, decisions)),
               ("adaptive_half_widths", lambda: figure_half_widths(decisions)))
    paths = [out_dir / f"{stem}.{fmt}" for stem, _ in figures for fmt in FORMATS]
    with atomic_outputs(*paths) as temps:  # all four files or none
        for i, (_, build) in enumerate(figures):
            _save(build(), temps[i * len(FORMATS):(i + 1) * len(FORMATS)])
    return paths
