"""μ_min and the stored energy of the S followed from flat over the unit quarter disc: the tables
the mechanics outcome model interpolates for every trial.

They do not depend on the rig, only on the elastica, so they are solved once and shipped with
the package (`unit_disc.npz`, seconds of CPU saved in every process that judges trials with the
mechanics model). The file records a digest of the code that solves them (this module and
elastica.py); when that code changes the tables are solved again instead, and
tests/test_mechanics_elastica.py says to regenerate the file:

    python -m flexflip_cli.mechanics.unit_disc

The values jump where the S followed from flat stops (its fold, or where it would dip below the
table) and at the rim of the reachable disc; bilinear interpolation across such a jump is wrong
over a whole cell (up to 8× in the energy, the μ_min > 2 verdict flipped at 0.4 % of points on
the 81 × 81 grid alone). So every cell of the coarse grid whose corners do not all show the same
view (S from flat, another shape, unreachable) carries its own `REFINE` × `REFINE` grid, which
narrows the band of wrong verdicts by that factor.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

AXIS = np.linspace(0.0, 1.0, 81)  # both axes of the coarse tables (x and z over the strip length)
REFINE = 8  # cells per coarse cell and axis where the view changes inside a cell
SHIPPED = Path(__file__).with_name("unit_disc.npz")
_STEP = float(AXIS[1] - AXIS[0])
_NU_TOL, _ENERGY_TOL = 0.01, 0.005


def code_digest() -> str:
    """SHA-256 of the code the tables come from (this module and the elastica)."""
    h = hashlib.sha256()
    for name in ("unit_disc.py", "elastica.py"):
        h.update(Path(__file__).with_name(name).read_bytes())
    return h.hexdigest()


def _values(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ν, energy and the view (0 unreachable, 1 the S from flat, 2 another shape) at (x, z)."""
    from flexflip_cli.mechanics.elastica import solve_grid

    g = solve_grid(x, z)
    has_s = np.isfinite(g.s_mu_min)
    view = np.where(np.isfinite(g.energy), np.where(has_s, 1, 2), 0).astype(np.int8)
    # μ_min = |sinh ν| passes through 0 where the force is normal to the tip, and towards the
    # rim both ν and the energy grow like 1 / (1 − r): the tables hold ν and U times
    # w = 1 − x² − z², smooth up to the rim (μ_min and U are formed after interpolating).
    w = 1.0 - x * x - z * z
    nu = np.where(view > 0, np.where(has_s, g.s_nu, g.nu) * w, 0.0)
    energy = np.where(view > 0, np.where(has_s, g.s_energy, g.energy) * w, 0.0)
    # The flat point: w = 0. Beyond the rim the tables hold the nearest reachable node's values,
    # so that a cell cut by the rim interpolates the strip's own; `UnitDiscTable` says
    # "unreachable" exactly.
    nu[(view > 0) & (w == 0.0)] = 0.0
    out = view == 0
    if out.any() and (~out).any():
        from scipy.spatial import cKDTree

        _, near = cKDTree(np.column_stack([x[~out], z[~out]])).query(np.column_stack([x[out], z[out]]))
        nu[out], energy[out] = nu[~out][near], energy[~out][near]
    mu = nu
    return mu, energy, view


def mixed_cells(view: np.ndarray) -> np.ndarray:
    """(i, j) of the coarse cells whose four corners do not all show the same view."""
    c = view[:-1, :-1]
    mixed = (c != view[1:, :-1]) | (c != view[:-1, 1:]) | (c != view[1:, 1:])
    return np.argwhere(mixed)


def patch_nodes(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x and z of the fine nodes of the given coarse cells, (n_cells, REFINE + 1, REFINE + 1) each."""
    t = np.linspace(0.0, 1.0, REFINE + 1)
    cells = np.asarray(cells, dtype=int).reshape(-1, 2)
    px = AXIS[cells[:, 0], None] + _STEP * t[None, :]
    pz = AXIS[cells[:, 1], None] + _STEP * t[None, :]
    return np.broadcast_to(px[:, :, None], (cells.shape[0], t.size, t.size)), np.broadcast_to(pz[:, None, :], (cells.shape[0], t.size, t.size))


def solve_coarse() -> dict[str, np.ndarray]:
    """ν w and U w on AXIS × AXIS, and the cells that get a fine patch: those whose corners show
    different views, and those whose centre the coarse grid misses (ν off by more than
    _NU_TOL, U by more than _ENERGY_TOL of itself), where a branch gives way to another of the
    same kind or the strip is pulled next to the flat state."""
    xx, zz = np.meshgrid(AXIS, AXIS, indexing="ij")
    nu, energy, view = _values(xx, zz)
    mid = (AXIS[:-1] + AXIS[1:]) / 2.0
    cx, cz = np.meshgrid(mid, mid, indexing="ij")
    c_nu, c_energy, c_view = _values(cx, cz)

    def average(t: np.ndarray) -> np.ndarray:
        return (t[:-1, :-1] + t[1:, :-1] + t[:-1, 1:] + t[1:, 1:]) / 4.0

    missed = (c_view > 0) & ((np.abs(average(nu) - c_nu) > _NU_TOL * (1.0 - cx * cx - cz * cz))
                             | (np.abs(average(energy) - c_energy) > _ENERGY_TOL * c_energy))
    cells = np.unique(np.concatenate([mixed_cells(view), np.argwhere(missed)]), axis=0)
    return {"nu": nu, "energy": energy, "cells": cells.astype(np.int16)}


def solve_patches(cells: np.ndarray) -> dict[str, np.ndarray]:
    """ν w and U w on the fine patches of `cells` (float32: they are interpolated, not reported)."""
    px, pz = patch_nodes(cells)
    nu, energy, _ = _values(px.ravel(), pz.ravel())
    return {"nu_patches": nu.reshape(px.shape).astype(np.float32),
            "energy_patches": energy.reshape(px.shape).astype(np.float32)}


def solve_tables() -> dict[str, np.ndarray]:
    """The coarse tables and the fine patches (see `solve_coarse`), solved."""
    coarse = solve_coarse()
    return {**coarse, **solve_patches(coarse["cells"])}


def shipped_tables() -> dict[str, np.ndarray] | None:
    """The shipped tables, if the file is there and was made by the code as it is now."""
    try:
        with np.load(SHIPPED) as f:
            if str(f["code_digest"]) != code_digest():
                return None
            return {k: f[k] for k in ("nu", "energy", "cells", "nu_patches", "energy_patches")}
    except (OSError, KeyError, ValueError):
        return None


def _bilinear(table: np.ndarray, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of `table` (…, nx, nz) at fractional indices (clipped inside)."""
    nx, nz = table.shape[-2:]
    fi, fj = np.clip(fi, 0.0, nx - 1.0), np.clip(fj, 0.0, nz - 1.0)
    i0, j0 = np.minimum(fi.astype(int), nx - 2), np.minimum(fj.astype(int), nz - 2)
    a, b = fi - i0, fj - j0
    return ((1 - a) * (1 - b) * table[..., i0, j0] + a * (1 - b) * table[..., i0 + 1, j0]
            + (1 - a) * b * table[..., i0, j0 + 1] + a * b * table[..., i0 + 1, j0 + 1])


@dataclass(frozen=True)
class UnitDiscTable:
    """One refined table of a value times w = 1 − x² − z²: bilinear on the coarse grid, on a cell's
    fine patch where it has one, divided by w."""

    coarse: np.ndarray
    patches: np.ndarray
    patch_of_cell: np.ndarray  # (80, 80) index into patches, −1 where the cell has none
    outside: float
    mu_from_nu: bool = False  # the table holds ν w; return μ_min = |sinh ν| (at most 1e6)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Values at points (N, 2) of (x, z) in units of L; `outside` where the tip is unreachable."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        x, z = pts[:, 0], pts[:, 1]
        # Reachable: z ≥ 0 and x² + z² < 1 (or the flat point), within the tables' x ≥ 0.
        inside = (x >= 0.0) & (z >= 0.0) & ((x * x + z * z < 1.0) | ((x == 1.0) & (z == 0.0)))
        out = np.full(x.size, self.outside)
        if not inside.any():
            return out
        gx, gz = x[inside] / _STEP, z[inside] / _STEP
        values = _bilinear(self.coarse, gx, gz)
        ci = np.minimum(gx.astype(int), self.patch_of_cell.shape[0] - 1)
        cj = np.minimum(gz.astype(int), self.patch_of_cell.shape[1] - 1)
        patch = self.patch_of_cell[ci, cj]
        fine = patch >= 0
        if fine.any():
            k = np.flatnonzero(fine)
            p = self.patches[patch[k]]
            fi, fj = (gx[k] - ci[k]) * REFINE, (gz[k] - cj[k]) * REFINE
            i0, j0 = np.minimum(fi.astype(int), REFINE - 1), np.minimum(fj.astype(int), REFINE - 1)
            a, b = fi - i0, fj - j0
            r = np.arange(k.size)
            values[k] = ((1 - a) * (1 - b) * p[r, i0, j0] + a * (1 - b) * p[r, i0 + 1, j0]
                         + (1 - a) * b * p[r, i0, j0 + 1] + a * b * p[r, i0 + 1, j0 + 1])
        w = 1.0 - x[inside] ** 2 - z[inside] ** 2
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            values = np.where(w > 0.0, values / w, np.inf)  # the flat point: ν and U/ε unbounded
            if self.mu_from_nu:
                values = np.minimum(np.abs(np.sinh(values)), 1e6)
            else:
                values = np.where(w > 0.0, values, 0.0)
        out[inside] = values
        return out


@functools.cache
def unit_disc_tables() -> tuple[UnitDiscTable, UnitDiscTable]:
    """The interpolators of μ_min (1e6 where the tip is unreachable) and energy (0 there), once per process."""
    t = shipped_tables() or solve_tables()
    index = np.full((AXIS.size - 1, AXIS.size - 1), -1, dtype=np.int32)
    cells = t["cells"].astype(int)
    if cells.size:
        index[cells[:, 0], cells[:, 1]] = np.arange(cells.shape[0])
    return (UnitDiscTable(t["nu"], t["nu_patches"], index, 1e6, mu_from_nu=True),
            UnitDiscTable(t["energy"], t["energy_patches"], index, 0.0))


def write_shipped(path: Path = SHIPPED) -> None:
    """Solve the tables and write them with the code's digest (atomically)."""
    tables = solve_tables()
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, **tables, code_digest=np.array(code_digest()))
    tmp.replace(path)


if __name__ == "__main__":
    write_shipped()
    print(f"wrote {SHIPPED}")
