"""μ_min and the stored energy of the S followed from flat over the unit quarter disc: the tables
the mechanics outcome model interpolates for every trial.

They do not depend on the rig, only on the elastica, so they are solved once and shipped with
the package (`unit_disc.npz`, about a second of CPU saved in every process that judges trials
with the mechanics model). The file records a digest of the code that solves them (this module
and elastica.py); when that code changes the tables are solved again instead, and
tests/test_mechanics_elastica.py says to regenerate the file:

    python -m flexflip_cli.mechanics.unit_disc
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np

AXIS = np.linspace(0.0, 1.0, 81)  # both axes of the tables (x and z over the strip length)
SHIPPED = Path(__file__).with_name("unit_disc.npz")


def code_digest() -> str:
    """SHA-256 of the code the tables come from (this module and the elastica)."""
    h = hashlib.sha256()
    for name in ("unit_disc.py", "elastica.py"):
        h.update(Path(__file__).with_name(name).read_bytes())
    return h.hexdigest()


def solve_tables() -> tuple[np.ndarray, np.ndarray]:
    """(μ_min, energy) on AXIS × AXIS, solved: the S's values where it exists, else the C's."""
    from flexflip_cli.mechanics.elastica import solve_grid

    xx, zz = np.meshgrid(AXIS, AXIS, indexing="ij")
    g = solve_grid(xx, zz)
    mu = np.where(np.isfinite(g.s_mu_min), g.s_mu_min, g.mu_min)
    energy = np.where(np.isfinite(g.s_energy), g.s_energy, g.energy)
    # Beyond the reachable disc the finger cannot hold the tip: no friction suffices there.
    return np.nan_to_num(mu, nan=np.inf, posinf=1e6), np.nan_to_num(energy, nan=0.0)


def shipped_tables() -> tuple[np.ndarray, np.ndarray] | None:
    """The shipped tables, if the file is there and was made by the code as it is now."""
    try:
        with np.load(SHIPPED) as f:
            if str(f["code_digest"]) != code_digest():
                return None
            return f["mu_min"], f["energy"]
    except (OSError, KeyError, ValueError):
        return None


@functools.cache
def unit_disc_tables() -> tuple:
    """The interpolators of μ_min (1e6 outside the disc) and energy (0 outside), once per process."""
    from scipy.interpolate import RegularGridInterpolator

    mu, energy = shipped_tables() or solve_tables()
    return (RegularGridInterpolator((AXIS, AXIS), mu, bounds_error=False, fill_value=1e6),
            RegularGridInterpolator((AXIS, AXIS), energy, bounds_error=False, fill_value=0.0))


def write_shipped(path: Path = SHIPPED) -> None:
    """Solve the tables and write them with the code's digest (atomically)."""
    mu, energy = solve_tables()
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, mu_min=mu, energy=energy, code_digest=np.array(code_digest()))
    tmp.replace(path)


if __name__ == "__main__":
    write_shipped()
    print(f"wrote {SHIPPED}")
