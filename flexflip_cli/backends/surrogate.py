"""The mock rig's outcome model: a seeded *surrogate* calibrated to the paper, not physics.

It reproduces what the paper reports of its 9100 trials, so that the analysis of a mock sweep
can be checked against known answers:

- success concentrates on a band around θ = −0.90 z + 120.5. The band's own centre line is
  θ = −0.95 z + 126.85 (the same θ at z = 127 mm): the paper's threshold-and-least-squares
  analysis of a band clipped by the tested θ range 0–12° flattens the slope, and these values
  make that analysis return the paper's −0.90 (see docs/methods/fit.md);
- the band is widest for x on a plateau around 60 mm and narrows toward 30 and 90 mm;
- failures carry the paper's modes: `no_contact` when z is too large for θ (above the band),
  `stuck_on_table` when too small (below it), `tip_not_pocketed` when x is too large.

Inside the band the success probability is `peak_success`; its edges are logistic with
`edge_sharpness` per degree; positioning noise blurs x and z.

Wear (to simulate drift for the sentinel): with `drift_peak_success` set, the peak stays at
`peak_success` up to trial `drift_after_trials`, then falls linearly to `drift_peak_success` over
the next `drift_over_trials` trials (default: as many again as `drift_after_trials`; 0 is a
step) and stays there. "Trial" is the trial index of the run: the position in the run order,
sentinel trials included, so a resumed run wears exactly as an uninterrupted one. The physics-based alternative is
`outcome_model = "mechanics"` (mechanics/simulator.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from flexflip_cli.backends.base import Judgement


@dataclass(frozen=True)
class SurrogateOutcome:
    """P(success | x, z, θ) of the calibrated band; parameters from the profile's [surrogate]."""

    slope_deg_per_mm: float = -0.95
    intercept_deg: float = 126.85
    peak_success: float = 0.97
    half_width_deg: float = 1.7
    edge_sharpness: float = 4.0
    x_best_mm: float = 60.0
    x_plateau_mm: float = 12.0
    x_falloff_mm: float = 8.0
    pocket_limit_mm: float = 72.0
    pocket_falloff_mm: float = 12.0
    position_noise_mm: float = 0.3
    drift_after_trials: int = 0
    drift_peak_success: float | None = None
    drift_over_trials: int | None = None

    @classmethod
    def from_mapping(cls, section: dict[str, Any]) -> SurrogateOutcome:
        return cls(**section)

    def peak_at(self, trial_index: int) -> float:
        """The band's peak success at a trial index of the run (the wear knobs; see above)."""
        if self.drift_peak_success is None or trial_index <= self.drift_after_trials:
            return self.peak_success
        over = self.drift_after_trials if self.drift_over_trials is None else self.drift_over_trials
        done = 1.0 if over <= 0 else min(1.0, (trial_index - self.drift_after_trials) / over)
        return self.peak_success + done * (self.drift_peak_success - self.peak_success)

    def at_trial(self, trial_index: int) -> SurrogateOutcome:
        """The model as worn at this trial of the run."""
        if self.drift_peak_success is None:
            return self
        return replace(self, peak_success=self.peak_at(trial_index))

    def width_deg(self, x_mm: np.ndarray | float) -> np.ndarray:
        """Half-width of the band at x: flat on the plateau, Gaussian fall-off beyond it."""
        beyond = np.maximum(np.abs(np.asarray(x_mm, float) - self.x_best_mm) - self.x_plateau_mm, 0.0)
        return self.half_width_deg * np.exp(-((beyond / self.x_falloff_mm) ** 2))

    def pocket_probability(self, x_mm: np.ndarray | float) -> np.ndarray:
        """Chance the strip's tip lands in the pocket: 1 up to the limit, falling beyond it."""
        beyond = np.maximum(np.asarray(x_mm, float) - self.pocket_limit_mm, 0.0)
        return np.exp(-((beyond / self.pocket_falloff_mm) ** 2))

    def band_probability(self, x_mm, z_mm, theta_deg) -> np.ndarray:
        d = np.asarray(theta_deg, float) - (self.slope_deg_per_mm * np.asarray(z_mm, float) + self.intercept_deg)
        edge = self.edge_sharpness * (np.abs(d) - self.width_deg(x_mm))
        return self.peak_success / (1.0 + np.exp(np.clip(edge, -50, 50)))

    def success_probability(self, x_mm, z_mm, theta_deg) -> np.ndarray:
        """P(success) without positioning noise."""
        return self.band_probability(x_mm, z_mm, theta_deg) * self.pocket_probability(x_mm)

    def trial_probabilities(self, x_mm: float, z_mm: float, theta_deg: float) -> tuple[float, float, float]:
        """(band offset θ − centre (deg), band probability, pocket probability) at one point:
        `band_probability` and `pocket_probability` in scalar arithmetic, for one trial at a time
        (numpy's per-call overhead would be most of a mock trial)."""
        d = theta_deg - (self.slope_deg_per_mm * z_mm + self.intercept_deg)
        beyond = max(abs(x_mm - self.x_best_mm) - self.x_plateau_mm, 0.0)
        width = self.half_width_deg * math.exp(-((beyond / self.x_falloff_mm) ** 2))
        edge = min(max(self.edge_sharpness * (abs(d) - width), -50.0), 50.0)
        band = self.peak_success / (1.0 + math.exp(edge))
        past_pocket = max(x_mm - self.pocket_limit_mm, 0.0)
        return d, band, math.exp(-((past_pocket / self.pocket_falloff_mm) ** 2))

    def decide(self, x_mm: float, z_mm: float, theta_deg: float, rng: np.random.Generator) -> Judgement:
        """One trial's outcome, with positioning noise, drawn from `rng`."""
        x = x_mm + rng.normal(0.0, self.position_noise_mm) if self.position_noise_mm else x_mm
        z = z_mm + rng.normal(0.0, self.position_noise_mm) if self.position_noise_mm else z_mm
        d, band, pocket = self.trial_probabilities(float(x), float(z), float(theta_deg))
        # float(f"{v:.4f}") is round(v, 4), the same float, without the printf round() calls.
        evidence = {"band_offset_deg": float(f"{d:.4f}"), "p_band": float(f"{band:.4f}"), "p_pocket": float(f"{pocket:.4f}")}
        if rng.random() >= band:
            mode = "no_contact" if d > 0 else "stuck_on_table"
            return Judgement("failure", mode, evidence)
        if rng.random() >= pocket:
            return Judgement("failure", "tip_not_pocketed", evidence)
        return Judgement("success", None, evidence)


def expected_feasible(model: SurrogateOutcome, x, z, theta, repeats: int = 5, threshold: float = 0.6):
    """P(rate >= threshold) per configuration, from the binomial law (for calibration checks)."""
    from scipy.stats import binom

    p = model.success_probability(x, z, theta)
    k_min = math.ceil(threshold * repeats - 1e-9)
    return binom.sf(k_min - 1, repeats, p)
