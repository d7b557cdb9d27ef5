"""The `flexflip` command line: parses, builds library objects, calls one function, prints.

Exit codes: 0 ok; 2 bad input (one line on stderr, nothing written); 3 hardware error; 4 storage
error (disk full or read-only: nothing half-written, committed trials kept);
130 interrupted (the run is resumable).
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional

import typer

from flexflip_cli.errors import FlexflipError, InputError, Interrupted, SafetyError

# The fits multiply small matrices; on a busy 2-core machine OpenBLAS threads only contend with
# each other (a band fit took twice as long with them). Set before numpy is first imported;
# a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flexflip_cli.cli_common import CONTEXT_SETTINGS, FlexflipGroup  # noqa: E402

app = typer.Typer(
    name="flexflip",
    help="Run, record and fit flex-and-flip grasping experiments.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts as written: "[hand]" is a profile table, not markup
    cls=FlexflipGroup,
    context_settings=CONTEXT_SETTINGS,
)

from flexflip_cli.cli_common import EXIT_HARDWARE, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, EXIT_STORAGE  # noqa: F401
from flexflip_cli.cli_common import ask_to_continue as _ask_to_continue
from flexflip_cli.cli_common import YesOpt
from flexflip_cli.cli_common import hms as _hms


def _print_version(value: bool) -> None:
    if value:
        from flexflip_cli import __version__

        typer.echo(f"flexflip {__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print flexflip's version and exit."),
) -> None:
    """Run, record and fit flex-and-flip grasping experiments."""


def fail(message: str, code: int = EXIT_INPUT) -> None:
    typer.echo(f"flexflip: error: {message}", err=True)
    raise typer.Exit(code)


def reports_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one line on stderr and their documented exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (FlexflipError, Interrupted) as exc:
            fail(str(exc), exc.exit_code)

    return wrapper


# --- shared option groups -----------------------------------------------------------------

ProfileOpt = typer.Option(None, "--profile", "-p", help="Hardware profile TOML (default: the built-in mock rig).")
XOpt = typer.Option(None, "--x", help="x range START:STOP:STEP in mm (inclusive). Default 30:90:10.")
ZOpt = typer.Option(None, "--z", help="z range in mm. Default 116:135:1.")
ThetaOpt = typer.Option(None, "--theta", help="θ range in degrees. Default 0:12:1.")
RepeatsOpt = typer.Option(None, "--repeats", help="Trials per configuration. Default 5.")
GridOpt = typer.Option(None, "--grid", help="Grid TOML file (x, z, theta, repeats); options above override it.")
OrderOpt = typer.Option("random", "--order", help="random | serpentine | blocked.")
SeedOpt = typer.Option(0, "--seed", help="Seed of the random order and of the mock rig.")
AdaptiveOpt = typer.Option(False, "--adaptive", help="Choose each batch by expected information gain (the grid gives the candidates).")
TargetSlopeOpt = typer.Option(None, "--target-slope", help="Adaptive: stop at this 95 % half-width of the slope (deg/mm). Default 0.05.")
TargetThetaOpt = typer.Option(None, "--target-theta", help="Adaptive: stop at this 95 % half-width of θ̂ at mid-z (deg). Default 0.5.")
MaxTrialsOpt = typer.Option(None, "--max-trials", help="Adaptive: never run more trials than this. Default 1820.")
BatchOpt = typer.Option(None, "--batch", help="Adaptive: trials per batch (the first, space-filling batch is twice this). Default 40.")
TargetsOpt = typer.Option(None, "--targets", help="Adaptive: what to aim at and stop on, a comma-separated subset of slope,theta,x. Default all three.")
XRuleOpt = typer.Option(None, "--x-rule", help="Adaptive: the x interval the full grid (--repeats) would most likely report (grid), "
                        "or the rule on the success rates (rates). Default grid.")
XToleranceOpt = typer.Option(None, "--x-tolerance", help="Adaptive: an x whose count/best lies within this of the x rule's cut "
                             "(P ≥ 0.9) is 'at the cut', decided. Default 0.05.")


# The adaptive targets' bounds: a half-width wider than these says nothing of the law.
MAX_TARGET_SLOPE, MAX_TARGET_THETA = 10.0, 90.0


def _adaptive_settings(adaptive: bool, order: str | None, target_slope: float | None, target_theta: float | None,
                       max_trials: int | None, batch: int | None, targets: str | None = None, x_rule: str | None = None,
                       x_tolerance: float | None = None):
    """The adaptive settings from the options (None for a grid sweep); misuse is bad input."""
    given = [n for n, v in (("--target-slope", target_slope), ("--target-theta", target_theta),
                            ("--max-trials", max_trials), ("--batch", batch), ("--targets", targets), ("--x-rule", x_rule),
                            ("--x-tolerance", x_tolerance)) if v is not None]  # fmt: skip
    if not adaptive:
        if given:
            raise InputError(f"{given[0]} needs --adaptive")
        return None
    if order is not None:
        raise InputError("--adaptive chooses the order itself (serpentine within each batch); drop --order")
    from flexflip_cli.cli_common import check_bounds
    from flexflip_cli.grid import MAX_TRIALS

    if target_slope is not None:
        check_bounds("--target-slope", target_slope, 0.0, MAX_TARGET_SLOPE, unit=" deg/mm", low_open=True)
    if target_theta is not None:
        check_bounds("--target-theta", target_theta, 0.0, MAX_TARGET_THETA, unit=" deg", low_open=True)
    if max_trials is not None and max_trials > MAX_TRIALS:
        raise InputError(f"--max-trials {max_trials:,} is above the bound of {MAX_TRIALS:,} trials per run")
    from flexflip_cli.adaptive.planner import AdaptiveSettings

    defaults = AdaptiveSettings()
    return AdaptiveSettings(
        target_slope=defaults.target_slope if target_slope is None else target_slope,
        target_theta=defaults.target_theta if target_theta is None else target_theta,
        max_trials=defaults.max_trials if max_trials is None else max_trials,
        batch=defaults.batch if batch is None else batch,
        targets=defaults.targets if targets is None else tuple(t.strip() for t in targets.split(",") if t.strip()),
        x_rule=defaults.x_rule if x_rule is None else x_rule.strip(),
        x_tolerance=defaults.x_tolerance if x_tolerance is None else x_tolerance,
    )


def _grid(grid_file: Path | None, x: str | None, z: str | None, theta: str | None, repeats: int | None):
    from dataclasses import replace

    from flexflip_cli.grid import AxisRange, GridError, GridSpec

    spec = GridSpec.from_toml(grid_file) if grid_file else GridSpec.paper()
    changes: dict[str, Any] = {}
    for name, text in (("x", x), ("z", z), ("theta", theta)):
        if text is not None:
            changes[name] = AxisRange.parse(text, name)
    if repeats is not None:
        if repeats < 1:
            raise GridError(f"--repeats must be >= 1, got {repeats}")
        changes["repeats"] = repeats
    return replace(spec, **changes)


SentinelOpt = typer.Option(
    None, "--sentinel", help="Watch for drift: a known-good configuration X,Z,THETA run every --sentinel-every trials."
)
SentinelEveryOpt = typer.Option(None, "--sentinel-every", help="Grid trials between sentinel trials (default 50).")
SentinelBaselineOpt = typer.Option(
    None, "--sentinel-baseline", help="The sentinel's known success rate (default: estimated from its first trials)."
)
SentinelDropOpt = typer.Option(None, "--sentinel-drop", help="The fall of that rate to detect (default 0.15).")
SentinelArlOpt = typer.Option(
    None, "--sentinel-arl", help="In-control average run length: sentinel trials per false alarm (default 5000)."
)
SentinelWarmupOpt = typer.Option(
    None, "--sentinel-warmup", help="Sentinel trials that estimate the baseline when it is not given (default 20)."
)


JsonSummaryOpt = typer.Option(False, "--json", help="Print how the run ended as one JSON object (in place of its path).")

NotifyOpt = typer.Option(
    None, "--notify", help="Shell command run for pause, alarm, stop, abort and finish, the event as JSON on stdin "
    "(overrides the profile's runner.on_event).",
)


def _sentinel(text: str | None, options: dict[str, Any]):
    """The SentinelSpec of --sentinel and its options; None without --sentinel."""
    given = [f"--sentinel-{k}" for k, v in options.items() if v is not None]
    if text is None:
        if given:
            raise InputError(f"{given[0]} needs --sentinel X,Z,THETA")
        return None
    from flexflip_cli.sentinel import SentinelSpec

    return SentinelSpec.parse(text, **{k: v for k, v in options.items() if v is not None})


# --- plan ---------------------------------------------------------------------------------


MAX_RIGS = 64  # `plan --rigs`: rigs of one shared run


@app.command()
@reports_errors
def plan(
    profile: Optional[Path] = ProfileOpt,
    x: Optional[str] = XOpt,
    z: Optional[str] = ZOpt,
    theta: Optional[str] = ThetaOpt,
    repeats: Optional[int] = RepeatsOpt,
    grid: Optional[Path] = GridOpt,
    order: Optional[str] = typer.Option(None, "--order", help="random | serpentine | blocked. Default random."),
    seed: int = SeedOpt,
    json_out: bool = typer.Option(False, "--json", help="Print the plan summary as JSON."),
    adaptive: bool = AdaptiveOpt,
    target_slope: Optional[float] = TargetSlopeOpt,
    target_theta: Optional[float] = TargetThetaOpt,
    max_trials: Optional[int] = MaxTrialsOpt,
    batch: Optional[int] = BatchOpt,
    targets: Optional[str] = TargetsOpt,
    x_rule: Optional[str] = XRuleOpt,
    x_tolerance: Optional[float] = XToleranceOpt,
    dry_run: bool = typer.Option(False, "--dry-run", help="Adaptive: simulate on the profile's mock outcome model."),
    outcome_model: Optional[str] = typer.Option(None, "--outcome-model", help="Adaptive: simulate on surrogate | mechanics."),
    sentinel: Optional[str] = SentinelOpt,
    sentinel_every: Optional[int] = SentinelEveryOpt,
    sentinel_baseline: Optional[float] = SentinelBaselineOpt,
    sentinel_drop: Optional[float] = SentinelDropOpt,
    sentinel_arl: Optional[float] = SentinelArlOpt,
    sentinel_warmup: Optional[int] = SentinelWarmupOpt,
    rigs: Optional[int] = typer.Option(None, "--rigs", help=f"Adaptive: the wall-clock time on N rigs of a shared run (1 to {MAX_RIGS})."),
) -> None:
    """Trial count, order, estimated rig time, and every pose checked against the profile's limits.

    With --adaptive: the trials and rig time an adaptive sweep will take, by simulating it on the
    profile's outcome model, next to the full grid's; with --rigs N, its wall-clock time as a
    shared run on N rigs and the share of it each rig waits at batch boundaries.
    """
    from flexflip_cli.grid import plan_order
    from flexflip_cli.profile import load_profile
    from flexflip_cli.runner import check_plan, estimate_rig_time

    watch = _sentinel(sentinel, {"every": sentinel_every, "baseline": sentinel_baseline, "drop": sentinel_drop,
                                 "arl": sentinel_arl, "warmup": sentinel_warmup})  # fmt: skip
    settings = _adaptive_settings(adaptive, order, target_slope, target_theta, max_trials, batch, targets, x_rule, x_tolerance)
    order = order or "random"
    if rigs is not None:
        if settings is None:
            raise InputError("--rigs estimates an adaptive shared run's wall-clock time; add --adaptive")
        from flexflip_cli.cli_common import check_bounds

        check_bounds("--rigs", rigs, 1, MAX_RIGS)
    if settings is None and (dry_run or outcome_model):
        raise InputError("--dry-run and --outcome-model choose the model --adaptive is simulated on; add --adaptive")
    if settings is not None:
        from flexflip_cli import sweeps

        prof = sweeps.prepare_profile(profile, dry_run, outcome_model)
    else:
        prof = load_profile(profile)
    spec = _grid(grid, x, z, theta, repeats)
    if settings is not None:
        settings.checked(spec)
    trials = plan_order(spec, order, seed)
    if watch is not None:
        from flexflip_cli.sentinel import insert_sentinels

        trials = insert_sentinels(trials, watch)
    check = check_plan(prof, trials)
    rig_s = estimate_rig_time(prof, trials)
    summary = {
        "profile": prof.name,
        "n_configs": spec.n_configs,
        "n_trials": len(trials),
        "order": order,
        "seed": seed,
        "grid": spec.to_mapping(),
        "estimated_rig_time_s": round(rig_s, 1),
        "poses_checked": check.n_poses,
        "violations": check.violations,
    }
    if settings is not None and check.ok:
        from flexflip_cli.sweeps import estimate_adaptive

        summary["adaptive"] = estimate_adaptive(prof, spec, settings, seed, rigs=rigs)
    if watch is not None:
        from flexflip_cli.sentinel import plan_summary

        summary["sentinel"] = plan_summary(watch, sum(t.sentinel for t in trials))
    if json_out:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(f"profile    {prof.name} ({prof.source})")
        typer.echo(f"grid       x {spec.x.as_list()}  z {spec.z.as_list()}  θ {spec.theta.as_list()}  × {spec.repeats}")
        typer.echo(f"trials     {len(trials)} ({spec.n_configs} configurations), order {order}, seed {seed}")
        typer.echo(f"rig time   ≈ {_hms(rig_s)} ({rig_s / max(1, len(trials)):.1f} s per trial)")
        typer.echo(f"poses      {check.n_poses} checked against the workspace and minimum TCP height")
        if "adaptive" in summary:
            a = summary["adaptive"]
            import textwrap

            # Wrapped to 80 columns under its own column: the design's reason can be long.
            typer.echo(textwrap.fill(
                f"≈ {a['n_trials']} trials, rig time ≈ {_hms(a['estimated_rig_time_s'])} "
                f"({100 * a['n_trials'] / max(1, len(trials)):.0f} % of the full grid's trials; "
                f"simulated on the {a['outcome_model']} model, seed {seed}: {a['reason']})",
                width=80, initial_indent="adaptive   ", subsequent_indent=" " * 11, break_on_hyphens=False))
            law = a["law"]
            if law:
                from flexflip_cli.adaptive.text import verdicts_text

                x_text = verdicts_text(law)
                typer.echo(f"           slope ±{law['slope_half_width']:.3f} deg/mm, θ̂({law['z_mid_mm']:g}) "
                           f"±{law['theta_half_width']:.2f}°, x {x_text}")
            if "rigs" in a:
                r = a["rigs"]
                typer.echo(textwrap.fill(
                    f"{r['n']} rig{'s' if r['n'] != 1 else ''}: wall ≈ {_hms(r['wall_s'])}, each rig idle "
                    f"{100 * r['idle_fraction']:.1f} % of it (the last trials of each of {a['n_batches']} batches, "
                    f"{_hms(r['idle_at_batch_ends_s'])} of rig time, and {r['planning_s']:g} s planning the next)",
                    width=80, initial_indent="rigs       ", subsequent_indent=" " * 11, break_on_hyphens=False))
        if watch is not None:
            from flexflip_cli.sentinel import format_plan_summary

            typer.echo(format_plan_summary(summary["sentinel"]))
    if not check.ok:
        for v in check.violations:
            typer.echo(f"flexflip: violation: {v}", err=True)
        fail(f"{len(check.violations)} pose/pressure limit violation(s)")


# --- sweep --------------------------------------------------------------------------------


@app.command()
@reports_errors
def sweep(
    profile: Optional[Path] = ProfileOpt,
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="New run directory (refused if it holds a run)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this directory."),
    x: Optional[str] = XOpt,
    z: Optional[str] = ZOpt,
    theta: Optional[str] = ThetaOpt,
    repeats: Optional[int] = RepeatsOpt,
    grid: Optional[Path] = GridOpt,
    order: Optional[str] = typer.Option(None, "--order", help="random | serpentine | blocked. Default random."),
    seed: int = SeedOpt,
    dry_run: bool = typer.Option(False, "--dry-run", help="Mock every device but keep the profile's geometry and limits."),
    label: str = typer.Option("", "--label", help="A label stored with the run."),
    outcome_model: Optional[str] = typer.Option(None, "--outcome-model", help="Mock rig only: surrogate | mechanics."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    store: Optional[str] = typer.Option(None, "--store", help="Shared run store postgresql://USER@HOST:PORT/DB (with --run)."),
    run_name: Optional[str] = typer.Option(None, "--run", help="Name of a new shared run in --store."),
    adaptive: bool = AdaptiveOpt,
    target_slope: Optional[float] = TargetSlopeOpt,
    target_theta: Optional[float] = TargetThetaOpt,
    max_trials: Optional[int] = MaxTrialsOpt,
    batch: Optional[int] = BatchOpt,
    targets: Optional[str] = TargetsOpt,
    x_rule: Optional[str] = XRuleOpt,
    x_tolerance: Optional[float] = XToleranceOpt,
    sentinel: Optional[str] = SentinelOpt,
    sentinel_every: Optional[int] = SentinelEveryOpt,
    sentinel_baseline: Optional[float] = SentinelBaselineOpt,
    sentinel_drop: Optional[float] = SentinelDropOpt,
    sentinel_arl: Optional[float] = SentinelArlOpt,
    sentinel_warmup: Optional[int] = SentinelWarmupOpt,
    notify: Optional[str] = NotifyOpt,
    json_out: bool = JsonSummaryOpt,
    yes: YesOpt = False,
) -> None:
    """Run a sweep (or resume one), journalling every trial."""
    from functools import partial

    from flexflip_cli import sweeps
    from flexflip_cli.cli_common import confirm_real_start

    confirm = partial(confirm_real_start, yes=yes)

    sentinel_options = {"every": sentinel_every, "baseline": sentinel_baseline, "drop": sentinel_drop,
                        "arl": sentinel_arl, "warmup": sentinel_warmup}  # fmt: skip
    given_sentinel = [f"--sentinel-{k}" for k, v in sentinel_options.items() if v is not None]
    if store is not None or run_name is not None:
        from flexflip_cli.cli_shared import shared_ref, sweep_shared

        ref = shared_ref(store, run_name)
        if out is not None or resume is not None:
            raise InputError("a shared run lives in --store; drop --out/--resume (resume it with `flexflip worker`)")
        settings = _adaptive_settings(adaptive, order, target_slope, target_theta, max_trials, batch, targets, x_rule, x_tolerance)
        watch = _sentinel(sentinel, sentinel_options)
        spec = _grid(grid, x, z, theta, repeats)
        sweep_shared(ref, sweeps.prepare_profile(profile, dry_run, outcome_model), spec, order or "random", seed, label,
                     progress, adaptive=settings, as_json=json_out, confirm=confirm, sentinel=watch)
        return
    if resume is not None:
        given = [n for n, v in (("--profile", profile), ("--out", out), ("--x", x), ("--z", z), ("--theta", theta),
                                ("--repeats", repeats), ("--grid", grid), ("--order", order),
                                ("--target-slope", target_slope), ("--target-theta", target_theta),
                                ("--max-trials", max_trials), ("--batch", batch), ("--targets", targets), ("--x-rule", x_rule),
                                ("--x-tolerance", x_tolerance), ("--sentinel", sentinel)) if v is not None]  # fmt: skip
        given += ["--adaptive"] if adaptive else []
        given += given_sentinel
        if given or dry_run or outcome_model:
            raise InputError(f"--resume takes the grid, order and profile from the run; drop {', '.join(given) or '--dry-run'}")
        store, prof = sweeps.open_run(resume, confirm=partial(confirm, what="resumed sweep"))
    else:
        settings = _adaptive_settings(adaptive, order, target_slope, target_theta, max_trials, batch, targets, x_rule, x_tolerance)
        watch = _sentinel(sentinel, sentinel_options)
        spec = _grid(grid, x, z, theta, repeats)
        prof = sweeps.prepare_profile(profile, dry_run, outcome_model)
        out = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{prof.name}"
        if settings is not None:
            store = sweeps.create_adaptive_run(out, prof, spec, settings, seed, label=label, sentinel=watch,
                                               confirm=confirm)
        else:
            store = sweeps.create_run(out, prof, spec, order or "random", seed, label=label, command="sweep", sentinel=watch,
                                      confirm=confirm)
        typer.echo(f"run        {store.path}", err=True)
    _run(store, prof, progress, notify, json_out)


def _run(store, prof, show_progress: bool, notify: str | None = None, as_json: bool = False) -> None:
    from flexflip_cli import sweeps
    from flexflip_cli.progress import progress_display

    if store.manifest.get("adaptive"):
        with sweeps.design_progress_display(enabled=show_progress) as (on_progress, on_decision):
            planner = sweeps.planner_for(store, on_decision)
            result = sweeps.run_stored(
                store, prof, on_progress=on_progress, on_pause=_ask_to_continue if sys.stdin.isatty() else None,
                planner=planner, notify=notify,
            )
        _report_result(store, result, as_json)
        return
    with progress_display(enabled=show_progress) as on_progress:
        result = sweeps.run_stored(
            store, prof, on_progress=on_progress, on_pause=_ask_to_continue if sys.stdin.isatty() else None,
            notify=notify,
        )
    _report_result(store, result, as_json)


def _report_result(store, result, as_json: bool = False) -> None:
    c = result.counts
    judged = c.get("success", 0) + c.get("failure", 0)
    rate = f"{100 * c.get('success', 0) / judged:.1f} %" if judged else "n/a"
    typer.echo(
        f"{result.status}: {result.done}/{result.total} trials, success {c.get('success', 0)}/{judged} ({rate}), "
        f"faults {c.get('fault', 0)}, rig time {_hms(result.rig_time_s)}, wall {result.wall_s:.1f} s",
        err=True,
    )
    if as_json:
        from flexflip_cli.cli_common import result_json

        typer.echo(json.dumps(result_json(str(store.path), result), indent=2))
    else:
        typer.echo(str(store.path))
    if result.status == "alarm":
        typer.echo(f"flexflip: {result.message}", err=True)
        raise typer.Exit(EXIT_HARDWARE)
    if result.status != "finished":
        typer.echo(f"flexflip: {result.message or 'not finished'}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED)


@app.command()
@reports_errors
def trials(
    at: str = typer.Option(..., "--at", help="One configuration X,Z,THETA (mm, mm, deg)."),
    repeats: int = typer.Option(65, "--repeats", help="Trials at that configuration (the paper's Table II: 65)."),
    label: str = typer.Option(..., "--label", help='What was tested, e.g. "Printing paper (80 gsm)".'),
    profile: Optional[Path] = ProfileOpt,
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="New run directory."),
    seed: int = SeedOpt,
    gsm: Optional[float] = typer.Option(None, "--gsm", help="Mock rig: the paper's grammage (strip.gsm), for the mechanics model."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Mock every device but keep the profile's limits."),
    outcome_model: Optional[str] = typer.Option(None, "--outcome-model", help="Mock rig only: surrogate | mechanics."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    notify: Optional[str] = NotifyOpt,
    json_out: bool = JsonSummaryOpt,
    yes: YesOpt = False,
) -> None:
    """Validation trials: one configuration repeated, as a run of its own (the paper's Table II)."""
    from dataclasses import replace
    from functools import partial

    from flexflip_cli.cli_common import confirm_real_start

    from flexflip_cli import sweeps
    from flexflip_cli.grid import AxisRange, GridSpec

    parts = at.split(",")
    try:
        x_mm, z_mm, theta_deg = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"--at: expected X,Z,THETA, got {at!r}") from None
    if repeats < 1:
        raise InputError(f"--repeats must be >= 1, got {repeats}")
    prof = sweeps.prepare_profile(profile, dry_run, outcome_model)
    if gsm is not None:
        if not (math.isfinite(gsm) and gsm > 0):
            raise InputError(f"--gsm must be a finite number > 0, got {gsm:g}")
        if prof.devices.get("judge") == "mock" and prof.outcome_model != "mechanics":
            raise InputError("--gsm changes only the mechanics outcome model; the mock surrogate "
                             "has no paper stiffness (add --outcome-model mechanics, or a profile "
                             "with [hand] and [mechanics] tables)")
        prof = replace(prof, data={**prof.data, "strip": {**prof.section("strip"), "gsm": gsm}})
    spec = GridSpec(AxisRange.checked(x_mm, x_mm, 1, "x"), AxisRange.checked(z_mm, z_mm, 1, "z"),
                    AxisRange.checked(theta_deg, theta_deg, 1, "theta"), repeats)  # fmt: skip
    out = out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-trials"
    store = sweeps.create_run(out, prof, spec, "blocked", seed, label=label, command="trials",
                              confirm=partial(confirm_real_start, yes=yes, what="validation trials"))
    typer.echo(f"run        {store.path}", err=True)
    _run(store, prof, progress, notify, json_out)


@app.command()
@reports_errors
def check(
    profile: Optional[Path] = ProfileOpt,
    move: bool = typer.Option(False, "--move", help="Also move to the observe pose and back (nothing moves without it)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON record per device."),
) -> None:
    """Connect each device in turn (arm, regulators, camera, localizer) and say what decides success; exit 3 if any failed."""
    from flexflip_cli.backends.devices_check import check_profile
    from flexflip_cli.profile import load_profile

    reports = check_profile(load_profile(profile), move=move)
    # The report, every device's lines, on stdout; what went wrong also as the last line on stderr.
    if json_out:
        typer.echo(json.dumps([{"device": r.device, "ok": r.ok, "lines": list(r.lines)} for r in reports], indent=2))
    else:
        for r in reports:
            typer.echo(r.render())
    failed = [r for r in reports if not r.ok]
    for r in failed:  # what went wrong, as diagnostics too
        typer.echo(r.render(), err=True)
    if failed:
        fail(f"check failed: {', '.join(r.device for r in failed)}", EXIT_HARDWARE)


def init_profile(
    out: Path = typer.Argument(..., help="The new profile file (refused if it exists)."),
    name: str = typer.Option("my_rig", "--name", help="The rig's name in the profile."),
) -> None:
    """Write a commented hardware profile to start a rig's own from; each value to replace is marked SET."""
    from flexflip_cli.profile import write_profile_template

    try:
        path = write_profile_template(out, name)
    except FlexflipError as exc:
        fail(str(exc), exc.exit_code)
    typer.echo(str(path))
    typer.echo(f"flexflip: replace the values marked SET, then `flexflip check --profile {path}`", err=True)


app.command("init-profile")(init_profile)
app.command("profile-template", hidden=True)(init_profile)  # the same command under its other name


# --- export, and the commands of the analysis, vision and hardware modules ---------------


@app.command()
@reports_errors
def export(
    run: Optional[Path] = typer.Argument(None, help="A run directory."),
    csv: Optional[Path] = typer.Option(None, "--csv", help="Write the trial table as CSV here."),
    parquet: Optional[Path] = typer.Option(None, "--parquet", help="Write it as Parquet (needs pyarrow)."),
    store: Optional[str] = typer.Option(None, "--store", help="Shared run store postgresql://USER@HOST:PORT/DB."),
    run_name: Optional[str] = typer.Option(None, "--run", help="Shared run name (with --store)."),
    package: Optional[Path] = typer.Option(None, "--package", help="Write a Frictionless data package into this new directory."),
) -> None:
    """Export a run's trial table, or the whole run as a publishable data package."""
    from flexflip_cli.cli_shared import source_of
    from flexflip_cli.stores.reading import local_copy
    from flexflip_cli.stores.sqlite import export_run

    source = source_of(run, store, run_name)
    if package is not None:
        from flexflip_cli.datapackage import write_package

        if csv is not None or parquet is not None:
            raise InputError("--package writes its own CSV and Parquet; give it alone")
        with local_copy(source) as run_dir:
            write_package(run_dir, package)
        typer.echo(str(package / "datapackage.json"))
        return
    if csv is None and parquet is None:
        raise InputError("give --csv PATH and/or --parquet PATH, or --package DIR")
    with local_copy(source) as run_dir:
        written_paths = export_run(run_dir, csv=csv, parquet=parquet)
    for written in written_paths:
        typer.echo(str(written))


def _register() -> None:
    from flexflip_cli import cli_analysis, cli_shared, cli_theory, cli_vision

    app.command("fit")(cli_analysis.fit)
    app.command("rates")(cli_analysis.rates)
    app.command("compare")(cli_analysis.compare)
    app.command("report")(cli_analysis.report)
    app.command("table")(cli_analysis.table)
    app.command("status")(cli_analysis.status)
    app.command("runs")(cli_analysis.runs)
    app.command("exclude")(cli_analysis.exclude)
    app.command("stop")(cli_analysis.stop)
    app.command("worker")(cli_shared.worker)
    app.command("pull")(cli_shared.pull)
    app.command("push")(cli_shared.push)
    app.command("tag")(cli_vision.tag_command)
    app.command("locate")(cli_vision.locate_command)
    app.add_typer(cli_theory.theory_app, name="theory", help="The paper's mechanics: elastica maps, tip paths.")
    app.command("calibrate-finger")(cli_theory.calibrate_finger)
    app.command("calibrate-model")(cli_theory.calibrate_model)


_register()


def main(argv: list[str] | None = None) -> None:
    """Entry point: usage errors become one line and exit 2, like every other bad input.

    SIGTERM unwinds like Ctrl-C (exit 130): clean-up runs, so no child process (the UR
    connection check) or temporary file outlives the command. A sweep installs its own policy.
    The console script (entry.py) installs the handlers before this module is imported.
    """
    from flexflip_cli.stop_control import ProcessSignals, run_command

    signals = ProcessSignals.installed()
    sys.exit(run_command(lambda: run_cli(sys.argv[1:] if argv is None else list(argv)), signals))


def run_cli(args: list[str]) -> int:
    """Run one command line; its exit code (a stop signal's Interrupted is the caller's)."""
    command = typer.main.get_command(app)
    try:
        # Bare `flexflip` shows the help, as asked for, not an (empty) usage error.
        rv = command.main(args=args or ["--help"], prog_name="flexflip", standalone_mode=False)
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        return EXIT_INTERRUPTED
    except typer.TyperException as exc:  # usage errors: unknown option, bad value, missing argument
        typer.echo(f"flexflip: error: {exc.format_message()}", err=True)
        return EXIT_INPUT if exc.exit_code in (1, 2) else exc.exit_code
    except FlexflipError as exc:
        typer.echo(f"flexflip: error: {exc}", err=True)
        return exc.exit_code
    return rv if isinstance(rv, int) else EXIT_OK


__all__ = ["app", "main", "SafetyError"]
