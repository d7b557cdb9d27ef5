import numpy as np
import pytest

from flexflip_cli.analysis.band import band_fit
from flexflip_cli.analysis.threshold import threshold_fit
from tests.synthetic import PlantedBand, make_band_trials

N_SEEDS = 15


@pytest.mark.slow
def test_band_model_is_closer_to_the_planted_law_than_thresholding() -> None:
    # Coverage of the band's intervals is measured in tests/test_coverage.py.
    truth = PlantedBand()
    zs = np.asarray(truth.z_mm)
    true_theta = truth.slope_deg_per_mm * zs + truth.intercept_deg
    band_closer = 0
    band_err, thr_err = [], []
    for seed in range(N_SEEDS):
        df = make_band_trials(seed)
        band = band_fit(df, n_draws=0).law
        thr = threshold_fit(df, n_boot=0)
        # Distance between lines: RMS θ difference over the tested z range.
        b = float(np.sqrt(np.mean((band.theta_hat_deg(zs) - true_theta) ** 2)))
        t = float(np.sqrt(np.mean((thr.theta_hat_deg(zs) - true_theta) ** 2)))
        band_err.append(b)
        thr_err.append(t)
        band_closer += b < t
        assert band.slope_deg_per_mm == pytest.approx(truth.slope_deg_per_mm, abs=0.04)
    assert np.mean(band_err) < np.mean(thr_err)
    assert band_closer / N_SEEDS >= 0.8


def test_thresholding_is_pulled_toward_the_roomier_side() -> None:
    # Where the band runs off the top of the θ range (low z), only its lower flank is tested, so
    # the feasible cells there sit below the centre: the threshold line is too low at low z.
    truth = PlantedBand()
    z_low = 117.0
    lows = [threshold_fit(make_band_trials(s), n_boot=0).theta_hat_deg(z_low) for s in range(8)]
    assert np.mean(lows) < truth.slope_deg_per_mm * z_low + truth.intercept_deg - 0.5


def test_band_model_recovers_the_x_profile_and_its_interval() -> None:
    fit = band_fit(make_band_trials(7), n_draws=300, seed=1)
    truth = PlantedBand()
    assert fit.converged
    xs = np.asarray(truth.x_mm)
    u = (xs - 60.0) / 30.0
    planted_peak = 1 / (1 + np.exp(-np.polynomial.polynomial.polyval(u, truth.peak_logit)))
    assert np.allclose(fit.model.peak(xs), planted_peak, atol=0.12)
    assert fit.to_json()["model"]["floor_identified"]
    planted_width = np.exp(np.polynomial.polynomial.polyval(u, truth.log_width))
    assert np.allclose(fit.model.width_deg(xs), planted_width, rtol=0.25)
    lo, hi = fit.law.x_interval_mm
    assert lo <= 60.0 <= hi
    (lo_lo, lo_hi), (hi_lo, hi_hi) = fit.law.x_interval_ci95_mm
    assert lo_lo <= lo <= lo_hi and hi_lo <= hi <= hi_hi
    doc = fit.to_json()
    assert set(doc["law"]) >= {"slope_deg_per_mm", "intercept_deg", "r2", "slope_ci95",
                               "intercept_ci95"}
    assert doc["method"] == "band"


def test_band_model_fits_a_single_x_validation_style_run() -> None:
    truth = PlantedBand(x_mm=(60.0,), repeats=8)
    fit = band_fit(make_band_trials(3, truth), n_draws=0)
    assert len(fit.model.q_coef) == 1
    assert fit.law.slope_deg_per_mm == pytest.approx(truth.slope_deg_per_mm, abs=0.1)
    assert fit.law.x_interval_mm == (60.0, 60.0)
