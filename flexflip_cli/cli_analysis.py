"""CLI commands over the analysis library: fit (with --method/--plot), report, table, status."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.errors import FlexflipError, InputError

# pandas, scipy.stats and matplotlib are imported by each command when it runs: importing them
# here cost every flexflip command (check, sweep, ...) about 1.5 s of start-up.


def _fail(exc: FlexflipError) -> typer.Exit:
    typer.echo(f"flexflip: error: {exc}", err=True)
    return typer.Exit(exc.exit_code)


def fit(
    run: Annotated[Path, typer.Argument(help="Run directory or CSV of trials.")],
    method: Annotated[str, typer.Option(help="threshold (the paper's) or band (max. likelihood).")]
    = "threshold",
    threshold: Annotated[float, typer.Option(help="Feasible = success rate ≥ this.")]
    = DEFAULT_THRESHOLD,
    x_fraction: Annotated[float, typer.Option(help="x interval: count ≥ this × the best.")]
    = DEFAULT_X_FRACTION,
    n_boot: Annotated[int, typer.Option(help="Bootstrap replicates / parameter draws.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the resampling.")] = 0,
    plot: Annotated[Optional[Path], typer.Option(help="Write the figures (PNG, SVG) here.")]
    = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the fit as JSON.")] = False,
) -> None:
    """Fit the z–θ law and the x interval. Exit 2 on bad input."""
    from flexflip_cli.analysis.figures import write_figures
    from flexflip_cli.analysis.load import load_trials
    from flexflip_cli.analysis.methods import fit_law, format_fit

    try:
        df = load_trials(run)
        law = fit_law(df, method, threshold, x_fraction, n_boot=n_boot, seed=seed)
        paths = write_figures(df, law, plot) if plot is not None else []
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(json.dumps(law.to_json(), indent=2) if as_json else format_fit(law))
    for path in paths:
        typer.echo(f"wrote {path}", err=as_json)


def report(
    run: Annotated[Path, typer.Argument(help="Run directory.")],
    out: Annotated[Path, typer.Option("--out", help="Directory for report.html.")],
    n_boot: Annotated[int, typer.Option(help="Bootstrap replicates.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the resampling.")] = 0,
) -> None:
    """Write one self-contained HTML report of a run. Exit 2 on bad input."""
    from flexflip_cli.analysis.report import write_report

    try:
        if not run.is_dir():
            raise InputError(f"{run} is not a run directory")
        path = write_report(run, out, n_boot=n_boot, seed=seed)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(f"wrote {path}")


def table(
    runs: Annotated[list[Path], typer.Argument(help="Validation runs (directories or CSVs).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print records as JSON.")] = False,
) -> None:
    """Print the paper's Table II (successes/trials, rate, Wilson 95 % CI) for the runs given."""
    from flexflip_cli.analysis.load import load_trials, read_manifest
    from flexflip_cli.analysis.table import format_table, table_records, table_rows

    try:
        labelled = []
        for run in runs:
            df = load_trials(run)
            label = read_manifest(run).get("label") if run.is_dir() else None
            labelled.append((str(label) if label else (run.name if run.is_dir() else run.stem),
                             df))
        rows = table_rows(labelled)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(json.dumps(table_records(rows), indent=2) if as_json else format_table(rows))


def status(
    run: Annotated[Path, typer.Argument(help="Run directory, possibly being written.")],
    watch: Annotated[bool, typer.Option(help="Refresh until the run stops.")] = False,
    interval_s: Annotated[float, typer.Option(help="Refresh period with --watch (s).")] = 2.0,
    max_updates: Annotated[int, typer.Option(hidden=True)] = 0,
) -> None:
    """Show a run's progress, successes, faults, ETA and current configuration."""
    from flexflip_cli.analysis.status import format_status, read_status

    updates = 0
    while True:
        try:
            st = read_status(run)
        except FlexflipError as exc:
            raise _fail(exc) from None
        typer.echo(format_status(st))
        updates += 1
        if not watch or st.status != "running" or (max_updates and updates >= max_updates):
            return
        typer.echo("")
        time.sleep(interval_s)
