"""CLI commands of a shared run (PostgreSQL): worker, pull, push, and `sweep --store`."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer

from flexflip_cli.cli_common import YesOpt, check_bounds, confirm_real_start
from flexflip_cli.errors import FlexflipError, InputError

MAX_REAL_TIME_FACTOR = 100.0  # `worker --real-time-factor`: a mock trial paced at most 100 × its rig time

def _fail(exc: FlexflipError) -> typer.Exit:
    typer.echo(f"flexflip: error: {exc}", err=True)
    return typer.Exit(exc.exit_code)


def shared_ref(store: str | None, run_name: str | None):
    """`--store URL --run NAME` as a SharedRun (both or neither), or None."""
    if store is None and run_name is None:
        return None
    from flexflip_cli.stores.postgres import SharedRun, check_run_name, check_url

    if store is None or run_name is None:
        raise InputError("a shared run needs both --store URL and --run NAME")
    return SharedRun(check_url(store), check_run_name(run_name))


def source_of(run: Path | None, store: str | None, run_name: str | None, what: str = "a run directory"):
    """What an analysis command reads: a run directory / CSV, or a shared run (never both)."""
    ref = shared_ref(store, run_name)
    if ref is not None and run is not None:
        raise InputError(f"give {what} or --store URL --run NAME, not both")
    if ref is None and run is None:
        raise InputError(f"give {what}, or --store URL --run NAME for a shared run")
    return ref if ref is not None else run


def work_shared(ref, prof, *, progress: bool, real_time_factor: float = 0.0, as_json: bool = False) -> None:
    """Join `ref` with `prof` and work it; prints like `sweep`, exit 130 if stopped."""
    from flexflip_cli import sweeps
    from flexflip_cli.rig import build_rig
    from flexflip_cli.cli_common import EXIT_INTERRUPTED, hms as _hms, ask_to_continue as _ask_to_continue
    from flexflip_cli.shared_worker import open_worker, run_worker, worker_seed

    sweeps.check_preconditions(prof)  # before joining the run and before anything moves
    store = open_worker(ref, prof)
    typer.echo(f"worker     {store.worker} ({prof.name}) on {ref}, lease {store.lease_s:g} s", err=True)
    try:
        rig = build_rig(prof, worker_seed(int(store.manifest.get("seed", 0)), store.worker))
    except BaseException:
        store.close()
        raise
    if store.manifest.get("adaptive"):
        display = sweeps.design_progress_display(enabled=progress)
    else:
        from flexflip_cli.progress import progress_display

        display = _no_decisions(progress_display(enabled=progress))
    with display as (on_progress, on_decision):
        result = run_worker(store, prof, rig, on_progress=on_progress, on_pause=_ask_to_continue,
                            real_time_factor=real_time_factor, planner=sweeps.planner_for(store, on_decision))
    c = result.counts
    judged = c.get("success", 0) + c.get("failure", 0)
    rate = f"{100 * c.get('success', 0) / judged:.1f} %" if judged else "n/a"
    share = "stopped at the sentinel's alarm" if result.status == "alarm" else result.message  # (the alarm: below)
    typer.echo(
        f"{result.status}: {result.done}/{result.total} trials of the run done, {share}; success {c.get('success', 0)}/{judged} "
        f"({rate}), faults {c.get('fault', 0)}, this rig's time {_hms(result.rig_time_s)}, wall {result.wall_s:.1f} s",
        err=True,
    )
    if as_json:
        import json

        from flexflip_cli.cli_common import result_json

        typer.echo(json.dumps(result_json(str(ref), result), indent=2))
    else:
        typer.echo(str(ref))
    if result.status == "alarm":  # the sentinel's chart (the store's, every rig's trials): as `sweep`, exit 3
        from flexflip_cli.cli_common import EXIT_HARDWARE

        typer.echo(f"flexflip: {result.message}", err=True)
        raise typer.Exit(EXIT_HARDWARE)
    if result.status != "finished":
        typer.echo(f"flexflip: {result.message}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED)


@contextmanager
def _no_decisions(display):
    """A grid sweep's progress display, shaped as the adaptive one (it has no decisions to show)."""
    with display as on_progress:
        yield on_progress, None


def sweep_shared(ref, prof, spec, order: str, seed: int, label: str, progress: bool, adaptive=None,
                 as_json: bool = False, confirm=None, sentinel=None) -> None:
    """`sweep --store URL --run NAME [--adaptive] [--sentinel X,Z,THETA]`: create the shared run
    (plan, or every candidate of an adaptive one, checked first), then work it."""
    from flexflip_cli import sweeps
    from flexflip_cli.stores.postgres import create_shared_run

    if adaptive is not None:
        trials, manifest = [], sweeps.adaptive_manifest(prof, spec, adaptive, seed, label=label, sentinel=sentinel)
        what = f"adaptive, at most {adaptive.max_trials} trials"
    else:
        trials, manifest = sweeps.plan_run(prof, spec, order, seed, label=label, command="sweep", sentinel=sentinel)
        what = f"{len(trials)} trials"
    if confirm is not None:  # the question before a real rig moves, before the shared run is created
        confirm(prof, adaptive.max_trials if adaptive is not None else len(trials), manifest["estimated_rig_time_s"])
    create_shared_run(ref, manifest, trials)
    typer.echo(f"run        {ref} created ({what}); more rigs: flexflip worker --store URL --run {ref.name} --profile P",
               err=True)
    work_shared(ref, prof, progress=progress, as_json=as_json)


def worker(
    store: Annotated[str, typer.Option("--store", help="Shared run store: postgresql://USER@HOST:PORT/DB.")],
    run_name: Annotated[str, typer.Option("--run", help="The shared run to work.")],
    profile: Annotated[Optional[Path], typer.Option("--profile", "-p", help="This rig's hardware profile TOML.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Mock every device but keep the profile's limits.")] = False,
    real_time_factor: Annotated[float, typer.Option(
        "--real-time-factor", help="Mock rig only: phase waits also take this × their rig time in wall time (0 to 100).")] = 0.0,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show the progress bar.")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="Print how this rig's share ended as one JSON object.")] = False,
    yes: YesOpt = False,
) -> None:
    """Join a shared run from this rig and work it until no trial is left. Exit 3 if the store is unreachable."""
    from flexflip_cli import sweeps

    try:
        check_bounds("--real-time-factor", real_time_factor, 0.0, MAX_REAL_TIME_FACTOR)
        ref = shared_ref(store, run_name)
        prof = sweeps.prepare_profile(profile, dry_run)
        if real_time_factor and not prof.is_mock:
            raise InputError("--real-time-factor paces a mock rig; use it with --dry-run or a mock profile")
        confirm_real_start(prof, None, None, yes=yes, what=f"worker on shared run {ref.name}")
        work_shared(ref, prof, progress=progress, real_time_factor=real_time_factor, as_json=as_json)
    except FlexflipError as exc:
        raise _fail(exc) from None


def pull(
    store: Annotated[str, typer.Option("--store", help="Shared run store URL.")],
    run_name: Annotated[str, typer.Option("--run", help="The shared run to pull.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="New run directory (refused if it exists).")],
) -> None:
    """Write a shared run as an ordinary run directory (manifest + SQLite journal), for archiving."""
    from flexflip_cli.stores.postgres import pull_run

    try:
        path = pull_run(shared_ref(store, run_name), out)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(str(path))


def push(
    run: Annotated[Path, typer.Argument(help="A local run directory.")],
    store: Annotated[str, typer.Option("--store", help="Shared run store URL.")],
    run_name: Annotated[Optional[str], typer.Option("--run", help="Name in the store (default: the directory's name).")]
    = None,
) -> None:
    """Upload a local run to a shared store, so more rigs can finish it with `flexflip worker`."""
    from flexflip_cli.stores.postgres import push_run

    try:
        ref = shared_ref(store, run_name or run.resolve().name)
        n = push_run(run, ref)
    except FlexflipError as exc:
        raise _fail(exc) from None
    typer.echo(f"pushed {n} trial rows as run {ref.name}", err=True)
    typer.echo(str(ref))
