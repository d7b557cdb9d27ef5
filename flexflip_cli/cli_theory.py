"""`flexflip theory ...` and `flexflip calibrate-finger`: thin commands over flexflip_cli.mechanics.

Exit codes: 0 done; 2 bad input (one line on stderr, nothing written).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Optional

import typer

from flexflip_cli.cli_common import CONTEXT_SETTINGS, FlexflipGroup
from flexflip_cli.errors import FlexflipError, InputError, ProfileError
from flexflip_cli.files import atomic_outputs

theory_app = typer.Typer(help="The paper's mechanics: elastica energy and friction maps, finger tip paths.",
                         rich_markup_mode=None,  # help as written: "[hand]" names a profile table
                         cls=FlexflipGroup, context_settings=CONTEXT_SETTINGS)


def _fail(err: FlexflipError) -> None:
    typer.echo(f"flexflip: error: {err}", err=True)
    raise typer.Exit(err.exit_code)


# The largest map grid: 2001 × 2001 points (about 4 million solves, minutes and ~1 GB).
MAX_MAP_POINTS_PER_AXIS = 2001


def _check_out(path: Path) -> None:
    if path.is_dir():
        raise InputError(f"{path} is a directory; give a file name")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise InputError(f"{path}: directory does not exist")
    if not os_access(parent):
        raise InputError(f"{path}: not writable")


def os_access(directory: Path) -> bool:
    """Whether files can be created in this directory."""
    import os

    return os.access(directory, os.W_OK)


@theory_app.command("point")
def point(x: float = typer.Option(..., "--x", help="X / L of finger #2"),
          z: float = typer.Option(..., "--z", help="Z / L of finger #2"),
          as_json: bool = typer.Option(False, "--json", help="print JSON")) -> None:
    """Least-energy admissible strip shape ending at (X, Z) (non-dimensional, L = R_f = 1)."""
    from flexflip_cli.mechanics.elastica import is_reachable, solve_point

    try:
        if not (math.isfinite(x) and math.isfinite(z)) or not is_reachable(x, z):
            raise InputError(f"(x, z) = ({x}, {z}) is outside the reachable region z >= 0, x² + z² < 1")
        sol = solve_point(x, z)
        if sol.branch == "unresolved":
            # Not seen on any map or random sample; said plainly if a start set ever misses one.
            raise InputError(f"(x, z) = ({x}, {z}): the solver found no equilibrium here (a solver failure, not your input)")
    except FlexflipError as err:
        _fail(err)
    keys = ("energy", "fx", "fz", "force", "mu_min", "tip_angle_deg", "above_table", "branch")
    row = {k: getattr(sol, k) for k in keys}
    # The other view (DESIGN, Mechanics): the upward S followed from the flat state, where it
    # reaches, whichever shape has the least energy; the paper's Fig. 3a draws this one.
    s_keys = ("energy", "fx", "fz", "force", "mu_min", "tip_angle_deg")
    s_row = None if sol.s_branch is None else {k: getattr(sol.s_branch, k) for k in s_keys}

    def finite(d: dict) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

    if as_json:
        typer.echo(json.dumps({**finite(row), "s_from_flat": None if s_row is None else finite(s_row)}))
    else:
        for k, v in row.items():
            typer.echo(f"{k:>14}  {v:.10g}" if isinstance(v, float) else f"{k:>14}  {v}")
        if s_row is None:
            typer.echo("the S followed from flat does not reach this point")
        else:
            typer.echo("the S followed from flat:")
            for k, v in s_row.items():
                typer.echo(f"{k:>14}  {v:.10g}")


@theory_app.command("map")
def energy_map(nx: int = typer.Option(201, "--nx", help="grid points in X over [-1, 1]"),
               nz: int = typer.Option(101, "--nz", help="grid points in Z over [0, 1]"),
               out: Path = typer.Option(..., "--out", "-o", help="CSV to write"),
               plot: Optional[Path] = typer.Option(None, "--plot", help="Fig. 3a / 3b: writes PLOT's .png and .svg"),
               view: str = typer.Option("s-from-flat", "--view", help="s-from-flat (the S followed from flat where it reaches: the map the simulator uses, the paper's Fig. 3a) or least (the least-energy shape)"),
               width: str = typer.Option("double", "--width", help="figure width: single (3.5 in) or double (7.2 in)")) -> None:
    """Energy and friction maps over the reachable region (the paper's Fig. 3a and 3b)."""
    from flexflip_cli.mechanics.figstyle import WIDTHS_IN, figure_paths
    from flexflip_cli.mechanics.maps import VIEWS, compute_map, plot_map, write_map_csv

    try:
        for name, n in (("--nx", nx), ("--nz", nz)):
            if not 2 <= n <= MAX_MAP_POINTS_PER_AXIS:
                raise InputError(f"{name} must be between 2 and {MAX_MAP_POINTS_PER_AXIS}, got {n}")
        if view not in VIEWS:
            raise InputError(f"--view: one of {', '.join(VIEWS)}")
        if width not in WIDTHS_IN:
            raise InputError("--width: single or double")
        _check_out(out)
        if plot is not None:
            for f in figure_paths(plot):
                _check_out(f)
    except FlexflipError as err:
        _fail(err)
    grid = compute_map(nx, nz)
    with atomic_outputs(out) as (tmp,):  # whole or not at all (a full disk leaves no partial CSV)
        write_map_csv(grid, tmp)
    written = [out]
    if plot is not None:
        written += list(plot_map(grid, plot, view, width))
    typer.echo("wrote " + ", ".join(map(str, written)))


@theory_app.command("paths")
def paths(profile: Path = typer.Option(..., "--profile", "-p", help="TOML with [hand], [mechanics], [strip], [regulators]"),
          plot: Optional[Path] = typer.Option(None, "--plot", help="the paper's Fig. 7: writes PLOT's .png and .svg"),
          x_mm: float = typer.Option(60.0, "--x-mm", help="hand x on the law (paper: 60)"),
          width: str = typer.Option("single", "--width", help="figure width: single (3.5 in) or double (7.2 in)"),
          view: str = typer.Option("s-from-flat", "--view", help="the energy map behind the paths: s-from-flat (the simulator's) or least"),
          as_json: bool = typer.Option(False, "--json", help="one JSON record per configuration")) -> None:
    """Finger #2 tip paths for configurations on θ = −0.90 z + 120.5 (the paper's Fig. 7)."""
    from flexflip_cli.mechanics.figstyle import WIDTHS_IN, figure_paths
    from flexflip_cli.mechanics.maps import VIEWS, law_paths, plot_paths

    try:
        if not math.isfinite(x_mm):
            raise InputError("--x-mm: must be a finite number")
        if width not in WIDTHS_IN:
            raise InputError("--width: single or double")
        if view not in VIEWS:
            raise InputError(f"--view: one of {', '.join(VIEWS)}")
        cfg = load_mechanics_config(profile)
        if plot is not None:
            for f in figure_paths(plot):
                _check_out(f)
    except FlexflipError as err:
        _fail(err)
    result = law_paths(cfg, x_mm)
    if as_json:
        typer.echo(json.dumps([{"x_mm": r.x_mm, "z_mm": r.z_mm, "theta_deg": r.theta_deg, "table_contact_mm": r.table_mm,
                                "min_z_nominal_mm": r.min_z_nominal_mm} for r in result], indent=2))
    for cfg_row in result if not as_json else ():
        typer.echo(f"x={cfg_row.x_mm:.0f} z={cfg_row.z_mm:.0f} θ={cfg_row.theta_deg:.1f}  "
                   f"table contact {cfg_row.table_mm:.1f} mm  min z {cfg_row.min_z_nominal_mm:.1f} mm")
    if plot is not None:
        png, svg = plot_paths(cfg, result, plot, width, view)
        typer.echo(f"wrote {png} and {svg}", err=as_json)


def load_mechanics_config(profile: Path):  # -> MechanicsConfig
    """MechanicsConfig from a TOML profile; ProfileError (exit 2) on any problem."""
    from flexflip_cli.mechanics.config import MechanicsConfig

    try:
        data = tomllib.loads(profile.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ProfileError(f"profile not found: {profile}") from None
    except UnicodeDecodeError:
        raise ProfileError(f"{profile}: not a TOML text file (not UTF-8)") from None
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ProfileError(f"{profile}: {err}") from None
    for table in ("hand", "mechanics", "strip", "regulators"):
        if not isinstance(data.get(table, {}), dict):
            raise ProfileError(f"{profile}: [{table}] must be a table, got {data[table]!r}")
    reg = data.get("regulators", {})
    pressures = []
    for key, default in (("p1_mpa", 0.15), ("p2_mpa", 0.3)):
        value = reg.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ProfileError(f"{profile}: regulators.{key} must be a pressure >= 0 (MPa), got {value!r}")
        pressures.append(float(value))
    return MechanicsConfig.from_mapping(data.get("hand", {}), data.get("mechanics", {}), data.get("strip", {}),
                                        *pressures)


def calibrate_finger(csv: Optional[Path] = typer.Option(None, "--csv", help="CSV with p_mpa, curvature_per_mm"),
                     images: Optional[Path] = typer.Option(None, "--images", help="directory of finger images"),
                     pressures: Optional[str] = typer.Option(None, "--pressures", help="comma-separated MPa, one per image (sorted by name)"),
                     mm_per_px: Optional[float] = typer.Option(None, "--mm-per-px", help="image scale in mm per pixel; needed with --images (measure a ruler in the frame)"),
                     out: Optional[Path] = typer.Option(None, "--out", "-o", help="write k_per_mpa and r2 as JSON"),
                     plot: Optional[Path] = typer.Option(None, "--plot", help="the paper's Fig. 5: writes PLOT's .png and .svg"),
                     width: str = typer.Option("single", "--width", help="figure width: single (3.5 in) or double (7.2 in)")) -> None:
    """Fit finger curvature against pressure (the paper's Fig. 5): prints k_per_mpa and R²."""
    import numpy as np

    from flexflip_cli.mechanics.figstyle import WIDTHS_IN, figure_paths
    from flexflip_cli.mechanics.finger import curvature_from_image, fit_curvature, plot_curvature_fit, read_curvature_csv

    try:
        if (csv is None) == (images is None):
            raise InputError("give exactly one of --csv or --images")
        if images is not None and mm_per_px is None:
            # A guessed scale would scale k by the same unknown factor, silently.
            raise InputError("--images needs --mm-per-px, the images' scale in mm per pixel (measure a ruler in the frame)")
        if mm_per_px is not None and not (math.isfinite(mm_per_px) and mm_per_px > 0):
            raise InputError("--mm-per-px: must be a positive number")
        if width not in WIDTHS_IN:
            raise InputError("--width: single or double")
        if out is not None:
            _check_out(out)
        if plot is not None:
            for f in figure_paths(plot):
                _check_out(f)
        if csv is not None:
            try:
                p, k = read_curvature_csv(csv)
            except (OSError, ValueError, UnicodeDecodeError) as err:
                raise InputError(str(err).splitlines()[0] if str(err) else f"{csv}: unreadable") from None
        else:
            if not images.is_dir():
                raise InputError(f"--images: {images} is not a directory")
            files = sorted(f for f in images.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
            try:
                p = np.array([float(v) for v in (pressures or "").split(",") if v.strip()])
            except ValueError:
                raise InputError("--pressures: comma-separated numbers") from None
            if not files or len(files) != p.size:
                raise InputError(f"--images: {len(files)} image(s) for {p.size} pressure(s)")
            if not np.all(np.isfinite(p)):
                raise InputError("--pressures: every pressure must be a finite number")
            import cv2

            # An unreadable file is reported once, below, not also in OpenCV's own log lines.
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
            k = []
            for f in files:
                img = cv2.imread(str(f))
                if img is None:
                    raise InputError(f"{f}: not a readable image")
                try:
                    k.append(curvature_from_image(img, mm_per_px))
                except ValueError as err:
                    raise InputError(f"{f}: {err}") from None
            k = np.array(k)
        try:
            fit = fit_curvature(p, k)
        except ValueError as err:
            raise InputError(str(err)) from None
    except FlexflipError as err:
        _fail(err)
    typer.echo(f"k_per_mpa = {fit.k_per_mpa:.6g} 1/(mm·MPa)   R² = {fit.r2:.5f}   n = {fit.n}")
    if out is not None:
        out.write_text(json.dumps({"k_per_mpa": fit.k_per_mpa, "r2": fit.r2, "n": fit.n}) + "\n")
    if plot is not None:
        png, svg = plot_curvature_fit(p, k, fit, plot, width)
        typer.echo(f"wrote {png} and {svg}")


def calibrate_model(run: Optional[Path] = typer.Argument(None, help="run directory whose trials the model is fitted to"),
                    profile: Path = typer.Option(..., "--profile", "-p", help="TOML profile with [hand] and [mechanics] (the start, and what is copied)"),
                    out: Path = typer.Option(..., "--out", "-o", help="new profile TOML with the fitted values (refused if it exists, unless --force)"),
                    force: bool = typer.Option(False, "--force", help="replace --out if it exists"),
                    n_boot: int = typer.Option(2000, "--n-boot", help="parametric-bootstrap replicates of the goodness of fit"),
                    seed: int = typer.Option(0, "--seed", help="seed of the bootstrap"),
                    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
                    store: Optional[str] = typer.Option(None, "--store", help="shared run store postgresql://USER@HOST:PORT/DB (with --run, in place of RUN)"),
                    run_name: Optional[str] = typer.Option(None, "--run", help="shared run name (with --store)")) -> None:
    """Fit the mechanics model's hand parameters (base offset and depth, compliance, flip energy, noise) to a run
    by maximum likelihood; write a copy of the profile with the fitted values marked `calibrated from RUN`."""
    from datetime import datetime, timezone

    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.stores.reading import local_copy
    from flexflip_cli.grid import check_seed
    from flexflip_cli.profile import load_profile

    try:
        source = source_of(run, store, run_name)
        check_seed(seed)
        if not 100 <= n_boot <= 100_000:
            raise InputError(f"--n-boot must be between 100 and 100000, got {n_boot}")
        _check_out(out)
        if out.exists() and not force:
            raise InputError(f"--out {out} exists; give a new file name, or --force to replace it")
        if out.resolve() == profile.resolve():
            raise InputError("--out is the --profile itself; write the calibrated copy to a new file")
        prof = load_profile(profile)
        text = profile.read_text(encoding="utf-8")
        from flexflip_cli.mechanics.calibrate import calibrate, calibrated_profile_text  # after the quick checks

        import numpy as np

        with local_copy(source) as run_dir:  # a shared run: pulled into a temporary run directory
            try:
                cal = calibrate(run_dir, prof, n_boot=n_boot, seed=seed)
            except (ArithmeticError, np.linalg.LinAlgError) as err:
                # Not seen on any run; said in one line if a run ever breaks the numerics.
                raise InputError(f"{run}: the fit failed numerically ({type(err).__name__}: {err}); nothing written") from None
        run = source  # what the copy and the output name: the directory, or the shared run
        date = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        try:
            new_text = calibrated_profile_text(text, cal, str(run), date)
        except ValueError as err:
            raise InputError(f"{profile}: {err}") from None
        # The copy must load as a profile before it replaces anything.
        from flexflip_cli.profile import parse_profile

        try:
            parse_profile(tomllib.loads(new_text), str(out))
        except tomllib.TOMLDecodeError as err:
            raise InputError(f"{profile}: the calibrated copy would not be valid TOML ({err}); nothing written") from None
        if out.exists() and not force:  # made by someone else while the fit ran
            raise InputError(f"--out {out} appeared while the fit ran; nothing written (--force replaces it)")
    except FlexflipError as err:
        _fail(err)
    # A parameter the run does not identify makes the copy a guess: written only when asked.
    refused = bool(cal.unidentified) and not force
    if not refused:
        with atomic_outputs(out) as (tmp,):
            tmp.write_text(new_text, encoding="utf-8")
    if as_json:
        doc = {**cal.to_json(), "run": str(run), "profile": str(profile), "out": str(out), "written": not refused,
               "date": date}
        typer.echo(json.dumps(_finite_or_null(doc), indent=2, allow_nan=False))
    else:
        typer.echo(f"run        {run}: {cal.n_trials} trials, {cal.n_configs} configurations")
        typer.echo(f"{'parameter':<20}{'start':>10}{'fitted':>10}   95 % interval ({cal.ci_method})")
        for name, value in cal.params.items():
            lo, hi = cal.ci95[name]
            note = "  NOT IDENTIFIED" if name in cal.unidentified else ""
            typer.echo(f"{name:<20}{cal.start[name]:>10.4g}{value:>10.4g}   {lo:.4g} to {hi:.4g}"
                       f"  ({cal.ci_method_of.get(name, 'wald')}){note}")
        g = cal.gof
        typer.echo(f"log-likelihood {cal.log_likelihood:.2f} (start {cal.log_likelihood_start:.2f})")
        typer.echo(f"fit        deviance {g.deviance:.1f} on {g.n_configs} configurations, bootstrap p = {g.p_deviance_bootstrap:.3f} "
                   f"(Pearson X² {g.pearson_x2:.1f}, p = {g.p_pearson_bootstrap:.3f}; {g.n_boot} replicates)")
    if refused:
        typer.echo(f"flexflip: error: not identified by this run: {', '.join(cal.unidentified_why)}; "
                   f"{out} not written (--force writes it)", err=True)
        raise typer.Exit(2)
    if not cal.converged:
        typer.echo(f"flexflip: warning: the fit did not converge cleanly: {cal.message}", err=True)
    if not as_json:
        typer.echo(f"wrote {out}")


def _finite_or_null(value):
    """NaN (an interval that could not be computed) as null in JSON."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    return value
