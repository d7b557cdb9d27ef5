"""A mechanics-based outcome model for the mock rig: finger #2's tip path against the strip.

Mechanisms (the paper's Sec. IV): the tip path must meet the table at or just beyond the strip's
tip (else `no_contact`); a path pressed into the table deeper than the finger's compliance sticks
(`stuck_on_table`); landing more than `pocket_delta_mm` inside the tip leaves the tip out of the
pocket (`tip_not_pocketed`); friction below μ_min of the flexed strip (the S followed from flat)
loses contact (`lost_contact`); and the flip needs the stored flexural energy to exceed an
estimated threshold, which is what makes stiffer paper succeed more often (Table II).
"""

from __future__ import annotations

import numpy as np

from flexflip_cli.backends.base import Judgement
from flexflip_cli.mechanics.config import PAPER_STIFFNESS_N_MM, MechanicsConfig, stiffness_from_gsm
from flexflip_cli.mechanics.finger import tip_path
from flexflip_cli.mechanics.unit_disc import unit_disc_tables

__all__ = ["PAPER_STIFFNESS_N_MM", "MechanicsConfig", "MechanicsOutcome", "stiffness_from_gsm"]

class MechanicsOutcome:
    """Judges one flex-and-flip trial at (x, z, θ) from the hand's geometry and the elastica."""

    def __init__(self, config: MechanicsConfig) -> None:
        self.config = config
        self._mu, self._energy = unit_disc_tables()

    def decide(self, x_mm: float, z_mm: float, theta_deg: float, rng: np.random.Generator) -> Judgement:
        """Success or failure (with its mode and evidence) of one trial at the commanded configuration."""
        c = self.config
        x = x_mm + rng.normal(0.0, c.position_noise_mm)
        z = z_mm + rng.normal(0.0, c.position_noise_mm)
        th = theta_deg + rng.normal(0.0, c.angle_noise_deg)
        p2 = max(c.p2_mpa + rng.normal(0.0, c.pressure_noise_mpa), 0.0)
        path = tip_path(c.finger, x, z, th, p2, n=240)
        ev: dict[str, float] = {"x_mm": x, "z_mm": z, "theta_deg": th, "p2_mpa": p2,
                                "penetration_mm": path.penetration_mm}
        below = np.flatnonzero(path.z_nominal_mm <= 0.0)
        if below.size == 0:
            ev["clearance_mm"] = float(np.min(path.z_nominal_mm))
            return Judgement("failure", "no_contact", ev)
        if path.penetration_mm > c.compliance_mm:
            return Judgement("failure", "stuck_on_table", ev)
        x_down, x_up = float(path.x_mm[below[0]]), float(path.x_mm[below[-1]])
        ev.update(touch_down_x_mm=x_down, lift_off_x_mm=x_up)
        if x_up < 0.0:
            return Judgement("failure", "no_contact", ev)
        delta = max(x_down, 0.0)
        ev["delta_mm"] = delta
        if delta > c.pocket_delta_mm:
            return Judgement("failure", "tip_not_pocketed", ev)
        # After lift-off the strip's tip rides on the finger: elastica states along the rest of the path.
        ell = c.flexed_length_mm - delta
        after = slice(below[-1], None)
        xe = (c.flexed_length_mm - path.x_mm[after]) / ell
        ze = path.z_mm[after] / ell
        pts = np.column_stack([xe, ze])
        mu_need = self._mu(pts)
        ev["mu_min"] = float(np.max(mu_need[1:])) if mu_need.size > 1 else 0.0
        energy_n_mm = float(np.max(self._energy(pts))) * c.rigidity_n_mm2 / ell
        ev["energy_n_mm"] = energy_n_mm
        if ev["mu_min"] > c.friction_mu:
            return Judgement("failure", "lost_contact", ev)
        if energy_n_mm < c.flip_energy_n_mm * np.exp(rng.normal(0.0, 0.5)):
            return Judgement("failure", "tip_not_pocketed", ev)
        return Judgement("success", None, ev)
