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
