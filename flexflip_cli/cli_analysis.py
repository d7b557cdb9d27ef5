"""CLI commands over the analysis library: fit (with --method/--plot), rates, report, table, status."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.cli_common import JsonOpt, NBootOpt, ResampleSeedOpt, check_bounds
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
# Several runs: pooled when their grid, profile and outcome source agree; `--by run` each alone.
RunsArg = Annotated[Optional[list[Path]], typer.Argument(
    help="Run directory or CSV of trials; several run directories of one grid, profile and outcome source "
    "are pooled (--by run: each alone).")]
ByOpt = Annotated[Optional[str], typer.Option(
    "--by", help="run: one result per run given, not pooled; rig (fit): per-rig success rates of a shared run.")]
XToleranceFitOpt = Annotated[Optional[float], typer.Option(
    "--x-tolerance", help="Band model: an x whose count/best lies within this of the cut (P ≥ 0.9) is 'at the cut'. "
    "Default: an adaptive run's own, else 0.05.")]


def fit(
    runs: RunsArg = None,
    method: Annotated[str, typer.Option(
        help="threshold (the paper's), band (max. likelihood) or both side by side.")]
    = "threshold",
    threshold: Annotated[float, typer.Option(help="Feasible = success rate ≥ this.")]
    = DEFAULT_THRESHOLD,
    x_fraction: Annotated[float, typer.Option(help="x interval: count ≥ this × the best.")]
    = DEFAULT_X_FRACTION,
    n_boot: NBootOpt = 1000,
    seed: ResampleSeedOpt = 0,
    plot: Annotated[Optional[Path], typer.Option(
        help="Write the figures (PNG, SVG) into this directory, or Fig. 5 as NAME.png / NAME.svg and the rest beside it.")]
    = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the fit as JSON.")] = False,
    by: ByOpt = None,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
    x_shape: XShapeOpt = None,
    x_rule: XRuleFitOpt = None,
    x_tolerance: XToleranceFitOpt = None,
    shape: ShapeOpt = None,
) -> None:
    """Fit the z–θ law and the x interval, with the band model's checks. Exit 2 on bad input."""
    from flexflip_cli.analysis.load import check_fit_options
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
        if by not in (None, "rig", "run"):
            raise InputError(f"--by: 'run' or 'rig', got {by!r}")
        if by == "run":
            if plot is not None:
                raise InputError("--plot draws one fit; give it without --by run")
            each = _read_each(runs, store, run_name)
            from flexflip_cli.analysis.methods import fit_report, format_report

            results = []
            for run, df in each:
                _note_exclusions(df, run)
                context = context_of(run, x_rule=x_rule, x_tolerance=x_tolerance, x_shape=x_shape, variant=shape,
                                     seed=seed)
                results.append((run, fit_report(df, method, threshold, x_fraction, n_boot=n_boot, seed=seed,
                                                source=source_of_trials(run, df), context=context)))
            if as_json:
                typer.echo(json.dumps({"by": "run", "runs": [{"run": str(run), **result.to_json()}
                                                             for run, result in results]}, indent=2))
            else:
                typer.echo("\n\n".join(f"run      {run}\n{format_report(result)}" for run, result in results))
            return
        source, df, pooled = _read_runs(runs, store, run_name, "a run directory or CSV")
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
    if as_json:
        typer.echo(json.dumps({**result.to_json(), **({"pooled": pooled.to_json()} if pooled else {})}, indent=2))
    else:
        typer.echo((pooled.line() + "\n" if pooled else "") + format_report(result))
    for path in paths:
        typer.echo(f"wrote {path}", err=as_json)


def rates(
    runs: RunsArg = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print records as JSON.")] = False,
    as_csv: Annotated[bool, typer.Option("--csv", help="Print CSV.")] = False,
    by: ByOpt = None,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
) -> None:
    """Per-configuration success rates with Wilson 95 % intervals (success/failure trials)."""
    from flexflip_cli.analysis.intervals import config_rates
    from flexflip_cli.analysis.provenance import source_of_trials

    try:
        if as_json and as_csv:
            raise InputError("choose one of --json and --csv")
        if by not in (None, "run"):
            raise InputError(f"--by: only 'run' is known, got {by!r}")
        pooled = None
        if by == "run":
            import pandas as pd

            each = _read_each(runs, store, run_name)
            for run, df in each:
                _note_exclusions(df, run)
            table = pd.concat([config_rates(df).assign(run=str(run)).pipe(lambda t: t[["run", *t.columns[:-1]]])
                               for run, df in each], ignore_index=True)
            source = " + ".join(sorted({source_of_trials(run, df) for run, df in each}))
        else:
            run_source, df, pooled = _read_runs(runs, store, run_name, "a run directory or CSV")
            source = source_of_trials(run_source, df)
            _note_exclusions(df)
            table = config_rates(df)
    except FlexflipError as exc:
        raise _fail(exc) from None
    table = table.rename(columns={"trials": "n"})
    if as_json:
        typer.echo(json.dumps({"source": source, "pooled": pooled.to_json() if pooled else None,
                               "configurations": json.loads(table.to_json(orient="records"))}, indent=2))
    elif as_csv:
        # Provenance as a column, as `export` writes it: a comment line would make pandas.read_csv
        # read the whole table as one column.
        if pooled:
            typer.echo(f"flexflip: note: {pooled.line().removeprefix('pooled').strip()}", err=True)
        typer.echo(table.assign(outcome_source=source).to_csv(index=False, float_format="%.6g"), nl=False)
    else:
        typer.echo(f"source   {source}")
        if pooled:
            typer.echo(pooled.line())
        text = lambda t: t.to_string(index=False, float_format=lambda v: f"{v:.3g}")  # noqa: E731
        if by == "run":  # a heading per run: a column of paths would push the table past 80 columns
            typer.echo("\n".join(f"run      {run}\n{text(part.drop(columns='run'))}"
                                  for run, part in table.groupby("run", sort=False)))
        else:
            typer.echo(text(table))


def report(
    runs: Annotated[Optional[list[Path]], typer.Argument(
        help="Run directory; several of one grid, profile and outcome source are pooled into one page "
        "(--by run: a page each).")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="The page (a name ending .html) or a directory for "
                                      "report.html and its figures.")] = ...,
    n_boot: Annotated[int, typer.Option(help="Bootstrap replicates.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the resampling.")] = 0,
    by: ByOpt = None,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
) -> None:
    """Write one self-contained HTML report of a run. Exit 2 on bad input."""
    from flexflip_cli.analysis.methods import validate_fit_options
    from flexflip_cli.analysis.load import Pooling, check_fit_options, load_pooled
    from flexflip_cli.analysis.report import write_report
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.stores.reading import is_run, local_copy

    try:
        validate_fit_options(DEFAULT_THRESHOLD, DEFAULT_X_FRACTION, n_boot)
        check_fit_options(seed=seed)
        from flexflip_cli.analysis.report import is_page_path

        if out.exists() and not out.is_dir() and not is_page_path(out):
            raise InputError(f"--out {out} is an existing file; give a directory for report.html or a page NAME.html")
        if by not in (None, "run"):
            raise InputError(f"--by: only 'run' is known, got {by!r}")
        runs = list(runs or [])
        for run in runs:
            if not run.is_dir():
                raise InputError(f"{run} is not a run directory")
        lines = []
        if by == "run":
            _read_each(runs, store, run_name)  # each one readable before a page is written
            if is_page_path(out):
                raise InputError(f"--by run writes a page per run: give --out a directory, not {out}")
            names = [run.resolve().name for run in runs]
            if len(set(names)) != len(names):
                raise InputError("--by run names each page's folder after its run: two runs share a name")
            for run, name in zip(runs, names):
                lines.append(f"wrote {write_report(run, out / name, n_boot=n_boot, seed=seed)}")
        elif len(runs) > 1:
            if store is not None or run_name is not None:
                raise InputError("give run directories or --store URL --run NAME, not both")
            lines.append(Pooling.of(load_pooled(runs)).line())
            lines.append(f"wrote {write_report(runs, out, n_boot=n_boot, seed=seed)}")
        else:
            source = source_of(runs[0] if runs else None, store, run_name)
            with local_copy(source) as run_dir:
                lines.append(f"wrote {write_report(run_dir, out, n_boot=n_boot, seed=seed)}")
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo("\n".join(lines))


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


def _note_exclusions(df, run=None) -> None:
    """Say on stderr how many trials `flexflip exclude` took out of what is printed."""
    from flexflip_cli.exclusions import exclusion_note

    note = exclusion_note(df)
    if note:
        typer.echo(f"flexflip: note: {f'{run}: ' if run is not None else ''}{note}", err=True)


def _read_runs(runs, store, run_name, what: str):
    """(source, trials, pooling or None): one run (directory, CSV or shared run), or several run
    directories pooled when grid, profile and outcome source agree (an InputError otherwise)."""
    from flexflip_cli.analysis.load import Pooling, load_pooled, load_trials
    from flexflip_cli.cli_shared import source_of

    runs = list(runs or [])
    if len(runs) > 1:
        if store is not None or run_name is not None:
            raise InputError("give run directories or --store URL --run NAME, not both")
        df = load_pooled(runs)
        return runs[0], df, Pooling.of(df)
    source = source_of(runs[0] if runs else None, store, run_name, what)
    return source, load_trials(source), None


def _read_each(runs, store, run_name) -> list:
    """[(run, trials)] of each run directory or CSV given, for `--by run` (no agreement needed)."""
    from flexflip_cli.analysis.load import load_trials

    runs = list(runs or [])
    if store is not None or run_name is not None or len(runs) < 2:
        raise InputError("--by run needs several run directories")
    if len({Path(r).resolve() for r in runs}) != len(runs):
        raise InputError("a run is given twice")
    return [(run, load_trials(run)) for run in runs]


def stop(
    run: Annotated[Optional[Path], typer.Argument(help="Run directory of a sweep running on this host.")] = None,
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Wait until the sweep has stopped.")] = True,
    store: StoreOpt = None,
    run_name: RunNameOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Stop a running sweep as a first Ctrl-C would: it finishes its trial, makes the rig safe and stops (resumable)."""
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.cli_status import request_stop, wait_stopped

    try:
        source = source_of(run, store, run_name, "a run directory")
        if not isinstance(source, Path):
            _stop_shared(source, wait, as_json)
            return
        owner = request_stop(run)
        typer.echo(f"flexflip: asked the sweep (pid {owner.pid}) to finish its trial and stop", err=True)
        if not wait:
            if as_json:
                typer.echo(json.dumps({"run": str(run), "asked": [owner.pid], "state": None}))
            return
        live = wait_stopped(run)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(json.dumps({"run": str(run), "asked": [owner.pid], "state": live.state}) if as_json
               else f"{run}: {live.describe()}")


def _stop_shared(ref, wait: bool, as_json: bool, interval_s: float = 0.5) -> None:
    """`stop --store URL --run R`: every worker of the shared run asked; with --wait, until none works it."""
    from flexflip_cli.shared_stop import request_stop
    from flexflip_cli.shared_store import read_shared_status

    asked = request_stop(ref)
    typer.echo(f"flexflip: asked {len(asked)} worker{'s' if len(asked) != 1 else ''} of {ref.name} to finish "
               "their trial and stop", err=True)
    st = None
    while wait:
        st = read_shared_status(ref)
        if not any(r["worker"] in asked and r["state"] in ("running", "stopping", "paused") for r in st["rigs"]):
            break
        time.sleep(interval_s)
    if as_json:
        typer.echo(json.dumps({"run": ref.name, "asked": asked, "state": st["state"] if st else None}))
    elif st is not None:
        typer.echo(f"{ref.name}: {st['state']}: {st['done']}/{st['planned']} trials done")


COMPARE_METHODS = ("band", "threshold")


def compare(
    run_a: Annotated[Path, typer.Argument(help="Run directory or CSV of trials (A).")],
    run_b: Annotated[Path, typer.Argument(help="Run directory or CSV of trials (B), on A's grid.")],
    method: Annotated[str, typer.Option(help="band (the band model's posterior; default) or threshold (the paper's).")]
    = "band",
    n_boot: NBootOpt = 1000,
    seed: ResampleSeedOpt = 0,
    as_json: JsonOpt = False,
) -> None:
    """Compare two runs of one design: B − A of the slope and of θ̂ at the reference z, with 95 %
    intervals and a test, and the x verdicts side by side. Exit 2 on bad input."""
    from flexflip_cli.analysis.compare import check_designs, compare_reports, design_of
    from flexflip_cli.analysis.load import check_fit_options, load_trials, read_manifest
    from flexflip_cli.analysis.provenance import source_of_trials

    try:
        check_fit_options(seed=seed)
        if method not in COMPARE_METHODS:
            raise InputError(f"unknown compare method {method!r}; choose one of {', '.join(COMPARE_METHODS)}")
        from flexflip_cli.analysis.methods import validate_fit_options

        validate_fit_options(DEFAULT_THRESHOLD, DEFAULT_X_FRACTION, n_boot)
        if n_boot == 0:
            raise InputError("--n-boot 0 gives no intervals to compare; give at least 1")
        if run_a.exists() and run_b.exists() and run_a.resolve() == run_b.resolve():
            raise InputError(f"{run_a} is given twice: compare two runs")
        frames = [load_trials(run) for run in (run_a, run_b)]
        manifests = [read_manifest(run) if run.is_dir() else {} for run in (run_a, run_b)]
        check_designs(str(run_a), design_of(manifests[0], frames[0]), str(run_b), design_of(manifests[1], frames[1]))
        from flexflip_cli.analysis.methods import fit_report
        from flexflip_cli.model.fit import context_of

        reports = [fit_report(df, method, n_boot=n_boot, seed=seed, source=source_of_trials(run, df),
                              context=context_of(run, seed=seed)) for run, df in zip((run_a, run_b), frames)]
        notes = []
        if reports[0].source != reports[1].source:
            notes.append(f"the outcomes come from different sources ({reports[0].source} vs {reports[1].source})")
        comparison = compare_reports(str(run_a), reports[0], str(run_b), reports[1], tuple(notes))
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(json.dumps(comparison.to_json(), indent=2) if as_json else comparison.format())
