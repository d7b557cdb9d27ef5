"""The mechanics model's configuration: the profile's [hand], [mechanics] and [strip] tables.

Kept apart from the model (simulator.py: scipy, the elastica), so that loading and validating a
profile costs no more than reading it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from flexflip_cli.errors import ProfileError

if TYPE_CHECKING:
    from flexflip_cli.mechanics.finger import FingerGeometry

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
        from flexflip_cli.mechanics.finger import FingerGeometry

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
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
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
