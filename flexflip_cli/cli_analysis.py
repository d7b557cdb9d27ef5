"""CLI commands over the analysis library: fit (with --method/--plot), rates, report, table, status."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.cli_common import check_bounds
from flexflip_cli.errors import FlexflipError, InputError

# pandas, scipy.stats and matplotlib are imported by each command when it runs: importing them
# here cost every flexflip command (check, sweep, ...) about 1.5 s of start-up.


MAX_INTERVAL_S = 3600.0  # `status --watch`: refreshed at least hourly


def _fail(exc: FlexflipError) -> typer.Exit:
    typer.echo(f"flexflip: error: {exc}", err=True)
    return typer.Exit(exc.exit_code)


# A shared run (PostgreSQL) in place of a run directory: `--store URL --run NAME`.
StoreOpt = Annotated[Optional[str], typer.Option("--store", help="Shared run store postgresql://USER@HOST:PORT/DB.")]
RunNameOpt = Annotated[Optional[str], typer.Option("--run", help="Shared run name (with --store).")]
# The band model's settings (model/fit.py): one definition for fit and report.
XShapeOpt = Annotated[Optional[str], typer.Option(
    "--x-shape", help="Band model's peak and width over x: auto (default; smooth unless the trials reject it, "
    "then free or pooled), smooth (quadratic), pooled (quadratic plus each x's shrunk departure; the design's) "
    "or free (per x). Default on an adaptive run: the run's own.")]
XRuleFitOpt = Annotated[Optional[str], typer.Option(
    "--x-rule", help="Band model's x interval: the one a full grid most likely reports (grid) or the rule on the "
    "rates (rates). Default: an adaptive run's own, else grid.")]
ShapeOpt = Annotated[Optional[str], typer.Option(
    "--shape", help="Band model across θ: plain, asymmetric (a half-width each side), curved (a quadratic "
    "centre line) or auto (the plain band unless the trials reject it; default).")]
XToleranceFitOpt = Annotated[Optional[float], typer.Option(
    "--x-tolerance", help="Band model: an x whose count/best lies within this of the cut (P ≥ 0.9) is 'at the cut'. "
    "Default: an adaptive run's own, else 0.05.")]


def fit(
    run: Annotated[Optional[Path], typer.Argument(help="Run directory or CSV of trials.")] = None,
    method: Annotated[str, typer.Option(
        help="threshold (the paper's), band (max. likelihood) or both side by side.")]
    = "threshold",
    threshold: Annotated[float, typer.Option(help="Feasible = success rate ≥ this.")]
    = DEFAULT_THRESHOLD,
    x_fraction: Annotated[float, typer.Option(help="x interval: count ≥ this × the best.")]
    = DEFAULT_X_FRACTION,
    n_boot: Annotated[int, typer.Option(
        help="Bootstrap replicates / parameter draws (0: no intervals).")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the resampling.")] = 0,
    plot: Annotated[Optional[Path], typer.Option(
        help="Write the figures (PNG, SVG) into this directory, or Fig. 5 as NAME.png / NAME.svg and the rest beside it.")]
    = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the fit as JSON.")] = False,
    by: Annotated[Optional[str], typer.Option("--by", help="rig: per-rig success rates where the rigs share configurations.")]
    = None,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
    x_shape: XShapeOpt = None,
    x_rule: XRuleFitOpt = None,
    x_tolerance: XToleranceFitOpt = None,
    shape: ShapeOpt = None,
) -> None:
    """Fit the z–θ law and the x interval, with the band model's checks. Exit 2 on bad input."""
    from flexflip_cli.analysis.load import check_fit_options, load_trials
    from flexflip_cli.analysis.provenance import source_of_trials
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.stores.reading import is_run

    try:
        check_fit_options(seed=seed, plot=plot)
        from flexflip_cli.analysis.methods import METHODS, validate_fit_options
        from flexflip_cli.model.fit import check_options, context_of

        # Every option before the input is opened (a reader maps the journal's index files).
        if method not in METHODS:
            raise InputError(f"unknown fit method {method!r}; choose one of {', '.join(METHODS)}")
        validate_fit_options(threshold, x_fraction, n_boot)
        check_options(x_rule, x_tolerance, x_shape, shape)
        if by not in (None, "rig"):
            raise InputError(f"--by: only 'rig' is known, got {by!r}")
        source = source_of(run, store, run_name, "a run directory or CSV")
        df = load_trials(source)
        _note_exclusions(df)
        from flexflip_cli.analysis.methods import fit_report, format_report  # the fit's modules, once the input reads

        if by == "rig":
            from flexflip_cli.analysis.rigs import compare_rigs

            comparison = compare_rigs(df)
            typer.echo(json.dumps(comparison.to_json(), indent=2) if as_json else comparison.format())
            for warning in comparison.warnings:
                typer.echo(f"flexflip: warning: {warning}", err=True)
            return
        context = context_of(source, x_rule=x_rule, x_tolerance=x_tolerance, x_shape=x_shape, variant=shape,
                             seed=seed)
        result = fit_report(df, method, threshold, x_fraction, n_boot=n_boot, seed=seed,
                            source=source_of_trials(source, df), context=context)
        paths = []
        if plot is not None:
            from flexflip_cli.analysis.figures import write_figures
            from flexflip_cli.analysis.plotpaths import figure_target

            paths = write_figures(df, result.law, plot)
            if is_run(source):  # not a CSV
                from flexflip_cli.adaptive.figures import write_adaptive_figures
                from flexflip_cli.stores.sqlite import read_batches

                paths += write_adaptive_figures(df, read_batches(source), figure_target(plot)[0])
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(json.dumps(result.to_json(), indent=2) if as_json else format_report(result))
    for path in paths:
        typer.echo(f"wrote {path}", err=as_json)


def rates(
    runs: Annotated[Optional[list[Path]], typer.Argument(
        help="Run directory or CSV of trials; several run directories of one grid and profile are pooled.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print records as JSON.")] = False,
    as_csv: Annotated[bool, typer.Option("--csv", help="Print CSV.")] = False,
    by: Annotated[Optional[str], typer.Option("--by", help="run: each run's rates, not the pooled ones.")] = None,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
) -> None:
    """Per-configuration success rates with Wilson 95 % intervals (success/failure trials)."""
    from flexflip_cli.analysis.intervals import config_rates
    from flexflip_cli.analysis.load import load_pooled, load_trials
    from flexflip_cli.analysis.provenance import source_of_trials
    from flexflip_cli.cli_shared import source_of

    try:
        if as_json and as_csv:
            raise InputError("choose one of --json and --csv")
        if by not in (None, "run"):
            raise InputError(f"--by: only 'run' is known, got {by!r}")
        runs = list(runs or [])
        if len(runs) > 1:
            if store is not None or run_name is not None:
                raise InputError("give run directories or --store URL --run NAME, not both")
            df = load_pooled(runs)
            source = " + ".join(sorted({source_of_trials(r) for r in runs}))
        else:
            run_source = source_of(runs[0] if runs else None, store, run_name, "a run directory or CSV")
            df = load_trials(run_source)
            source = source_of_trials(run_source, df)
        if by == "run" and "run" not in df.columns:
            raise InputError("--by run needs several run directories")
        _note_exclusions(df)
        if by == "run":
            import pandas as pd

            table = pd.concat([config_rates(part).assign(run=name)[["run", *config_rates(part).columns]]
                               for name, part in df.groupby("run", sort=False)], ignore_index=True)
        else:
            table = config_rates(df)
    except FlexflipError as exc:
        raise _fail(exc) from None
    table = table.rename(columns={"trials": "n"})
    if as_json:
        typer.echo(json.dumps({"source": source, "configurations": json.loads(
            table.to_json(orient="records"))}, indent=2))
    elif as_csv:
        # Provenance as a column, as `export` writes it: a comment line would make pandas.read_csv
        # read the whole table as one column.
        typer.echo(table.assign(outcome_source=source).to_csv(index=False, float_format="%.6g"), nl=False)
    else:
        typer.echo(f"source   {source}")
        typer.echo(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))


def report(
    run: Annotated[Optional[Path], typer.Argument(help="Run directory.")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="The page (a name ending .html) or a directory for "
                                      "report.html and its figures.")] = ...,
    n_boot: Annotated[int, typer.Option(help="Bootstrap replicates.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the resampling.")] = 0,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
) -> None:
    """Write one self-contained HTML report of a run. Exit 2 on bad input."""
    from flexflip_cli.analysis.methods import validate_fit_options
    from flexflip_cli.analysis.load import check_fit_options
    from flexflip_cli.analysis.report import write_report
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.stores.reading import is_run, local_copy

    try:
        validate_fit_options(DEFAULT_THRESHOLD, DEFAULT_X_FRACTION, n_boot)
        check_fit_options(seed=seed)
        from flexflip_cli.analysis.report import is_page_path

        if out.exists() and not out.is_dir() and not is_page_path(out):
            raise InputError(f"--out {out} is an existing file; give a directory for report.html or a page NAME.html")
        source = source_of(run, store, run_name)
        if not is_run(source):
            raise InputError(f"{run} is not a run directory")
        with local_copy(source) as run_dir:
            path = write_report(run_dir, out, n_boot=n_boot, seed=seed)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(f"wrote {path}")


def table(
    runs: Annotated[Optional[list[Path]], typer.Argument(help="Validation runs (directories or CSVs).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print records as JSON.")] = False,
    store: StoreOpt = None,
    run_names: Annotated[Optional[list[str]], typer.Option("--run", help="Shared run name(s) in --store.")] = None,
    paper: Annotated[bool, typer.Option("--paper", help="Beside each run, the paper's Table II row for the same paper "
                                        "(by the grammage its label names and its profile's strip.gsm).")] = False,
    pool: Annotated[bool, typer.Option("--pool", help="Allow a run of several configurations: one row pooling them all.")]
    = False,
) -> None:
    """Print the paper's Table II (successes/trials, rate, Wilson 95 % CI) for the runs given."""
    from flexflip_cli.analysis.load import load_trials, read_manifest
    from flexflip_cli.analysis.provenance import source_of_trials
    from flexflip_cli.analysis.table import format_table, n_configurations, table_records, table_rows
    from flexflip_cli.cli_shared import shared_ref
    from flexflip_cli.stores.reading import is_run, run_label, run_name

    try:
        sources: list = list(runs or [])
        if store is not None or run_names:
            sources += [shared_ref(store, name) for name in (run_names or [None])]
        if not sources:
            raise InputError("give validation runs (directories or CSVs), or --store URL --run NAME")
        labelled = []
        grammages: list[float | None] = []
        pooled: list[str] = []
        for run in sources:
            df = load_trials(run)
            _note_exclusions(df)
            n_configs = n_configurations(df)
            name = run_name(run)
            if n_configs > 1 and not pool:
                # Table II rows are validation runs at one configuration; pooling a grid's rates is
                # a different number, given only when asked for.
                raise InputError(f"{name} holds {n_configs} configurations, Table II one per run "
                                 f"(flexflip trials); `flexflip rates` gives each, --pool one row of them all")
            if n_configs > 1:
                pooled.append(f"{name}: one row pooling {n_configs} configurations")
            manifest = read_manifest(run) if is_run(run) else {}
            labelled.append((run_label(run, manifest), df, source_of_trials(run, df)))
            grammages.append(_run_gsm(manifest))
        rows = table_rows(labelled)
    except FlexflipError as exc:
        raise _fail(exc) from None
    for note in pooled:
        typer.echo(f"flexflip: note: {note}", err=True)
    if not paper:
        typer.echo(json.dumps(table_records(rows), indent=2) if as_json else format_table(rows))
        return
    from flexflip_cli.analysis.table import format_table_with_paper, match_paper

    matches = [match_paper(row.label, g) for row, g in zip(rows, grammages)]
    if as_json:
        records = [{**r, "gsm": m.gsm, "paper": None if m.row is None else m.row.to_json(), "paper_match": m.to_json()}
                   for r, m in zip(table_records(rows), matches)]
        typer.echo(json.dumps(records, indent=2))
    else:
        import shutil

        typer.echo(format_table_with_paper(rows, matches, width=shutil.get_terminal_size().columns))


def _run_gsm(manifest: dict) -> float | None:
    """The strip's grammage a run was made with (its profile's strip.gsm), if recorded."""
    profile = manifest.get("profile")
    strip = profile.get("strip") if isinstance(profile, dict) else None
    gsm = strip.get("gsm") if isinstance(strip, dict) else None
    return float(gsm) if isinstance(gsm, (int, float)) and not isinstance(gsm, bool) else None


def status(
    run: Annotated[Optional[Path], typer.Argument(help="Run directory, possibly being written.")] = None,
    watch: Annotated[bool, typer.Option(help="Refresh until the run reaches a final state.")] = False,
    interval_s: Annotated[float, typer.Option(help="Refresh period with --watch (s, at most 3600).")] = 2.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the status as one JSON object.")]
    = False,
    max_updates: Annotated[int, typer.Option(hidden=True)] = 0,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
) -> None:
    """Show a run's state (running, finished, stopped, ..., or stopped because its process is gone),
    progress, successes, faults, ETA and current configuration (per rig on a shared run)."""
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.cli_status import show_status

    try:
        check_bounds("--interval-s", interval_s, 0.0, MAX_INTERVAL_S, unit=" s", low_open=True)
        source = source_of(run, store, run_name, "a run directory")
    except FlexflipError as exc:
        raise _fail(exc) from None
    show_status(source, watch=watch, interval_s=interval_s, as_json=as_json, max_updates=max_updates)


def runs(
    folder: Annotated[Optional[Path], typer.Argument(help="Folder of run directories (default: runs).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON record per run.")] = False,
    store: StoreOpt = None,
) -> None:
    """List the runs in a folder (or a shared store): state, trials done, kind, outcome source, last heartbeat."""
    from flexflip_cli.stores.reading import format_runs, run_summaries

    try:
        if store is not None and folder is not None:
            raise InputError("give a folder of runs or --store URL, not both")
        rows, folder = run_summaries(folder, store)
    except FlexflipError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
    elif rows:
        typer.echo(format_runs(rows))
    else:
        typer.echo(f"flexflip: no runs in {folder}", err=True)
    for row in rows:
        if row["state"] == "unreadable":
            typer.echo(f"flexflip: warning: {row['run']}: {row['state_text']}", err=True)


def exclude(
    run: Annotated[Path, typer.Argument(help="Run directory (it may be running).")],
    trial: Annotated[list[int], typer.Option("--trial", help="Trial index to exclude (repeat for several).")],
    reason: Annotated[str, typer.Option("--reason", help="Why (kept in the journal with who and when).")] = "",
    undo: Annotated[bool, typer.Option("--undo", help="Count the trial(s) again.")] = False,
) -> None:
    """Exclude trials after the fact (a strip that slipped, a bumped camera): journaled, never deleted."""
    from flexflip_cli.stores.sqlite import exclude_trials

    try:
        active = exclude_trials(run, list(trial), reason, undo=undo)
    except FlexflipError as exc:
        raise _fail(exc) from None
    for t in trial:
        typer.echo(f"{'included again' if undo else 'excluded'}: trial {t} of {run}" + (f" ({reason})" if reason else ""))
    typer.echo(f"{len(active)} trial{'s' if len(active) != 1 else ''} of {run} excluded now", err=True)


def _note_exclusions(df) -> None:
    """Say on stderr how many trials `flexflip exclude` took out of what is printed."""
    from flexflip_cli.exclusions import exclusion_note

    note = exclusion_note(df)
    if note:
        typer.echo(f"flexflip: note: {note}", err=True)


def stop(
    run: Annotated[Path, typer.Argument(help="Run directory of a sweep running on this host.")],
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Wait until the sweep has stopped.")] = True,
) -> None:
    """Stop a running sweep as a first Ctrl-C would: it finishes its trial, makes the rig safe and stops (resumable)."""
    from flexflip_cli.cli_status import request_stop, wait_stopped

    try:
        owner = request_stop(run)
        typer.echo(f"flexflip: asked the sweep (pid {owner.pid}) to finish its trial and stop", err=True)
        if not wait:
            return
        live = wait_stopped(run)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(f"{run}: {live.describe()}")
