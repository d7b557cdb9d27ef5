from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.figures import write_figures
from flexflip_cli.analysis.threshold import threshold_fit
from tests.synthetic import PlantedBand, make_band_trials


@pytest.mark.parametrize("method", ["threshold", "band"])
def test_figures_are_written_and_not_blank(tmp_path: Path, method: str) -> None:
    df = make_band_trials(5)
    fit = threshold_fit(df, n_boot=0) if method == "threshold" else band_fit(df, n_draws=0).law
    paths = write_figures(df, fit, tmp_path / "figs")
    assert sorted(p.name for p in paths) == sorted(
        f"{stem}.{ext}" for stem in ("fig5_feasible_3d", "rate_per_x", "feasible_per_x")
        for ext in ("png", "svg"))
    for path in paths:
        assert path.stat().st_size > 5000
        if path.suffix == ".png":
            pixels = matplotlib.image.imread(path)
            assert pixels.shape[0] > 200 and pixels.shape[1] > 300
            assert float(np.var(pixels[..., :3])) > 1e-3
        else:
            text = path.read_text()
            assert text.lstrip().startswith("<?xml") and "<svg" in text and "</svg>" in text


def test_figures_for_a_single_x_run(tmp_path: Path) -> None:
    df = make_band_trials(2, PlantedBand(x_mm=(60.0,)))
    paths = write_figures(df, threshold_fit(df, n_boot=0), tmp_path)
    assert len(paths) == 6 and all(p.stat().st_size > 0 for p in paths)


@pytest.mark.parametrize("method", ["threshold", "band"])
def test_fig5_plane_stays_in_the_tested_box_with_a_legend_and_the_trial_count(method: str) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from flexflip_cli.analysis.figures import figure_feasible_3d
    from flexflip_cli.analysis.intervals import config_rates

    df = make_band_trials(5)
    fit = threshold_fit(df, n_boot=0) if method == "threshold" else band_fit(df, n_draws=0).law
    fig = figure_feasible_3d(config_rates(df), fit)
    ax = fig.axes[0]
    planes = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    assert planes
    t_lo, t_hi = fit.theta_range_deg
    z_lo, z_hi = fit.z_range_mm
    # The plane and the x-interval lines span the z range where θ̂ stays inside the θ range.
    a, b = fit.slope_deg_per_mm, fit.intercept_deg
    ends = sorted(((t_lo - b) / a, (t_hi - b) / a))
    want = (max(z_lo, ends[0]), min(z_hi, ends[1]))
    lines = [ln for ln in ax.lines if ln.get_label().startswith("optimal") or ln.get_color() == "tab:red"]
    assert len(lines) == 2
    for ln in lines:
        _, z, theta = ln.get_data_3d()
        assert (min(z), max(z)) == (pytest.approx(want[0]), pytest.approx(want[1]))
        assert t_lo - 1e-9 <= min(theta) and max(theta) <= t_hi + 1e-9
    legend = ax.get_legend()
    assert legend is not None and any("x interval" in t.get_text() for t in legend.get_texts())
    assert f"n = {fit.n_trials} trials" in ax.get_title()
    assert fit.to_json()["n_trials"] == fit.n_trials
