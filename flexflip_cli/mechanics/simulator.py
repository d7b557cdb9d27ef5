"""A mechanics-based outcome model for the mock rig: finger #2's tip path against the strip.

Mechanisms (the paper's Sec. IV): the tip path must meet the table at or just beyond the strip's
tip (else `no_contact`); a path pressed into the table deeper than the finger's compliance sticks
(`stuck_on_table`); landing more than `pocket_delta_mm` inside the tip leaves the tip out of the
pocket (`tip_not_pocketed`); friction below μ_min of the flexed strip (the S followed from flat)
loses contact (`lost_contact`); and the flip needs the stored flexural energy to exceed an
estimated threshold, which is what makes stiffer paper succeed more often (Table II).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from flexflip_cli.backends.base import Judgement
from flexflip_cli.errors import ProfileError
from flexflip_cli.mechanics.elastica import solve_grid
from flexflip_cli.mechanics.finger import FingerGeometry, tip_path

# Bending stiffness per unit width (N·mm) of the paper presets. Assumption (estimated): R_f ∝
# gsm³ at constant density and modulus (thickness ∝ gsm), anchored at 0.30 N·mm for 80 gsm copy
# paper (E ≈ 4 GPa, t ≈ 0.1 mm: E t³ / 12 ≈ 0.33 N·mm).
PAPER_STIFFNESS_N_MM: dict[int, float] = {g: 0.30 * (g / 80.0) ** 3 for g in (70, 80, 100, 140, 160, 200)}


def stiffness_from_gsm(gsm: float) -> float:
    """Bending stiffness per unit width (N·mm) for a paper of this grammage (R_f ∝ gsm³)."""
    return 0.30 * (gsm / 80.0) ** 3


@dataclass(frozen=True)
class MechanicsConfig:
    """Hand geometry, strip and contact parameters of the mechanics model (mm, MPa, N·mm)."""

    finger_length_mm: float
    base_offset_mm: float
    base_depth_mm: float
    finger_angle_deg: float
    k_per_mpa: float
    flexed_length_mm: float
    compliance_mm: float
    pocket_delta_mm: float
    friction_mu: float
    flip_energy_n_mm: float
    position_noise_mm: float
    angle_noise_deg: float
    pressure_noise_mpa: float
    strip_length_mm: float
    strip_width_mm: float
    gsm: float
    bending_stiffness_n_mm: float
    p1_mpa: float
    p2_mpa: float

    @property
    def rigidity_n_mm2(self) -> float:
        """Flexural rigidity R_f of the whole strip width (N·mm²)."""
        return self.bending_stiffness_n_mm * self.strip_width_mm

    @property
    def finger(self) -> FingerGeometry:
        return FingerGeometry(self.finger_length_mm, self.base_offset_mm, self.base_depth_mm,
                              self.finger_angle_deg, self.k_per_mpa)

    @classmethod
    def from_mapping(cls, hand: dict[str, Any], mechanics: dict[str, Any], strip: dict[str, Any],
                     p1_mpa: float, p2_mpa: float) -> MechanicsConfig:
        """Validate the profile's [hand], [mechanics], [strip] tables; ProfileError names the key."""
        spec = {
            "hand": (hand, {"finger_length_mm": ">0", "base_offset_mm": ">=0", "base_depth_mm": ">=0",
                            "finger_angle_deg": "angle", "k_per_mpa": ">0"}),
            "mechanics": (mechanics, {"flexed_length_mm": ">0", "compliance_mm": ">0",
                                      "pocket_delta_mm": ">0", "friction_mu": ">0",
                                      "flip_energy_n_mm": ">=0", "position_noise_mm": ">=0",
                                      "angle_noise_deg": ">=0", "pressure_noise_mpa": ">=0"}),
            "strip": (strip, {"length_mm": ">0", "width_mm": ">0", "gsm": ">0"}),
        }
        values: dict[str, float] = {}
        for table, (data, keys) in spec.items():
            if not isinstance(data, dict):
                raise ProfileError(f"{table}: must be a table")
            optional = {"bending_stiffness_n_mm"} if table == "mechanics" else set()
            unknown = set(data) - set(keys) - optional
            if table != "strip" and unknown:
                raise ProfileError(f"{table}.{sorted(unknown)[0]}: unknown key")
            for key, rule in keys.items():
                name = f"{table}.{key}"
                if key not in data:
                    raise ProfileError(f"{name}: missing")
                v = data[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise ProfileError(f"{name}: must be a number")
                if rule == ">0" and not v > 0:
                    raise ProfileError(f"{name}: must be > 0")
                if rule == ">=0" and not v >= 0:
                    raise ProfileError(f"{name}: must be >= 0")
                if rule == "angle" and not 0 < v < 180:
                    raise ProfileError(f"{name}: must be in (0, 180)")
                values["strip_" + key if table == "strip" and key != "gsm" else key] = float(v)
        stiff = mechanics.get("bending_stiffness_n_mm", stiffness_from_gsm(values["gsm"]))
        if isinstance(stiff, bool) or not isinstance(stiff, (int, float)) or not stiff > 0:
            raise ProfileError("mechanics.bending_stiffness_n_mm: must be > 0")
        for name, p in (("regulators.p1_mpa", p1_mpa), ("regulators.p2_mpa", p2_mpa)):
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 < p <= 1.0:
                raise ProfileError(f"{name}: must be in (0, 1] MPa")
        if values["flexed_length_mm"] > values["strip_length_mm"]:
            raise ProfileError("mechanics.flexed_length_mm: must be <= strip.length_mm")
        values.update(bending_stiffness_n_mm=float(stiff), p1_mpa=float(p1_mpa), p2_mpa=float(p2_mpa))
        return cls(**{f.name: values[f.name] for f in fields(cls)})

    def with_paper(self, gsm: float) -> MechanicsConfig:
        """The same rig with a paper preset of this grammage (R_f ∝ gsm³)."""
        from dataclasses import replace

        return replace(self, gsm=float(gsm), bending_stiffness_n_mm=stiffness_from_gsm(gsm))


class MechanicsOutcome:
    """Judges one flex-and-flip trial at (x, z, θ) from the hand's geometry and the elastica."""

    def __init__(self, config: MechanicsConfig) -> None:
        self.config = config
        # The S followed from flat over the unit quarter disc, once: trials only interpolate it.
        ax = np.linspace(0.0, 1.0, 81)
        xx, zz = np.meshgrid(ax, ax, indexing="ij")
        g = solve_grid(xx, zz)
        mu = np.where(np.isfinite(g.s_mu_min), g.s_mu_min, g.mu_min)
        energy = np.where(np.isfinite(g.s_energy), g.s_energy, g.energy)
        # Beyond the reachable disc the finger cannot hold the tip: no friction suffices there.
        self._mu = RegularGridInterpolator((ax, ax), np.nan_to_num(mu, nan=np.inf, posinf=1e6), bounds_error=False, fill_value=1e6)
        self._energy = RegularGridInterpolator((ax, ax), np.nan_to_num(energy, nan=0.0), bounds_error=False, fill_value=0.0)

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
