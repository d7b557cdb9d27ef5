"""Sweeps as the CLI starts them: profile → plan → checked → run directory → rig → journal."""

from __future__ import annotations

import math

from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

from flexflip_cli.errors import SafetyError
from flexflip_cli.events import DEFAULT_NOTIFY_TIMEOUT_S, Event, EventLog, Notifier, fan_out
from flexflip_cli.grid import GridSpec, PlannedTrial, plan_order
from flexflip_cli.profile import Profile, load_profile, profile_from_manifest
from flexflip_cli.rig import Rig, build_rig
from flexflip_cli.runner import StopControl, Sweep, SweepProgress, SweepResult, check_plan, estimate_rig_time
from flexflip_cli.sentinel import SentinelMonitor, SentinelSpec, design_chart, insert_sentinels
from flexflip_cli.stores.sqlite import RunStore

if TYPE_CHECKING:
    from flexflip_cli.adaptive.planner import AdaptivePlanner, AdaptiveSettings


# The CLI's question before a real rig's first move: (profile, trials, rig time in s) -> None or InputError.
Confirm = Callable[[Profile, Any, Any], None]


def prepare_profile(path: Path | None, dry_run: bool, outcome_model: str | None = None) -> Profile:
    """Load a profile; a dry run mocks every device, and may pick the mock's outcome model."""
    from dataclasses import replace

    from flexflip_cli.errors import InputError
    from flexflip_cli.profile import OUTCOME_MODELS, mechanics_config

    prof = load_profile(path)
    if outcome_model is not None:
        if outcome_model not in OUTCOME_MODELS:
            raise InputError(f"--outcome-model must be one of {', '.join(OUTCOME_MODELS)}")
        prof = replace(prof, data={**prof.data, "outcome_model": outcome_model})
        if outcome_model == "mechanics":
            mechanics_config(prof)
        if not (dry_run or prof.is_mock):
            raise InputError("--outcome-model chooses the mock rig's model; use it with --dry-run or a mock profile")
    return prof.as_dry_run() if dry_run else prof


def journal_sync(prof: Profile) -> str:
    """FULL (fsync every commit) on a real rig; NORMAL on mocks and dry runs, where a commit still
    survives a killed process (WAL) and only a power cut could lose the last rows — simulated
    trials a rerun with the same seed gives again, not robot hours."""
    choice = prof.section("runner")["journal_sync"]
    if choice != "auto":
        return choice
    return "normal" if prof.is_mock or prof.dry_run else "full"


def create_run(
    out: Path,
    prof: Profile,
    spec: GridSpec,
    order: str,
    seed: int,
    *,
    label: str = "",
    command: str = "sweep",
    extra: dict | None = None,
    sentinel: SentinelSpec | None = None,
    confirm: Confirm | None = None,
) -> RunStore:
    """Plan and check everything, then create the run; bad input writes nothing. `confirm` (the
    CLI's question before a real rig moves) is asked last, before anything is written."""
    trials, manifest = plan_run(prof, spec, order, seed, label=label, command=command, extra=extra, sentinel=sentinel)
    if confirm is not None:
        confirm(prof, len(trials), manifest["estimated_rig_time_s"])
    return RunStore.create(out, manifest, trials, sync=journal_sync(prof))


def plan_run(
    prof: Profile, spec: GridSpec, order: str, seed: int, *, label: str = "", command: str = "sweep",
    extra: dict | None = None, sentinel: SentinelSpec | None = None,
) -> tuple[list, dict]:
    """The planned trials, checked against the profile's limits, and the run's manifest."""
    from flexflip_cli.analysis.provenance import outcome_source

    trials = plan_order(spec, order, seed)
    if sentinel is not None:
        trials = insert_sentinels(trials, sentinel)
        extra = {**(extra or {}), "sentinel": sentinel_manifest(sentinel)}
    check = check_plan(prof, trials)
    if not check.ok:
        raise SafetyError(f"{len(check.violations)} limit violation(s), first: {check.violations[0]} (see `flexflip plan`)")
    check_preconditions(prof)
    manifest = {
        "command": command,
        "label": label,
        "seed": seed,
        "order": order,
        "grid": spec.to_mapping(),
        "dry_run": prof.dry_run,
        "mock_rig": prof.is_mock,
        "outcome_source": outcome_source(prof.devices, prof.outcome_model),
        "profile_source": prof.source,
        "profile": prof.data,
        "estimated_rig_time_s": round(estimate_rig_time(prof, trials), 1),
        **(extra or {}),
    }
    return trials, manifest


def create_adaptive_run(
    out: Path, prof: Profile, spec: GridSpec, settings: AdaptiveSettings, seed: int, *, label: str = "",
    sentinel: SentinelSpec | None = None, confirm: Confirm | None = None,
) -> RunStore:
    """An adaptive run: every candidate configuration checked now, the plan grown batch by batch."""
    manifest = adaptive_manifest(prof, spec, settings, seed, label=label, sentinel=sentinel)
    if confirm is not None:
        confirm(prof, settings.max_trials, manifest["estimated_rig_time_s"])
    return RunStore.create(out, manifest, [], sync=journal_sync(prof))


def adaptive_manifest(prof: Profile, spec: GridSpec, settings: AdaptiveSettings, seed: int, *, label: str = "",
                      sentinel: SentinelSpec | None = None) -> dict[str, Any]:
    """The manifest of a new adaptive run (a run directory's or a shared run's), its settings and
    every candidate configuration (and the sentinel's) checked against the profile's limits first."""
    settings.checked(spec)
    candidates = candidate_trials(spec)
    extra: dict[str, Any] = {}
    checked = candidates
    if sentinel is not None:
        extra["sentinel"] = sentinel_manifest(sentinel)
        checked = candidates + [PlannedTrial(len(candidates), -1, 0, sentinel.x_mm, sentinel.z_mm, sentinel.theta_deg,
                                             sentinel=True)]
    check = check_plan(prof, checked)
    if not check.ok:
        raise SafetyError(f"{len(check.violations)} limit violation(s), first: {check.violations[0]} (see `flexflip plan`)")
    per_trial = estimate_rig_time(prof, candidates) / max(1, len(candidates))
    return {
        "command": "sweep",
        "label": label,
        "seed": seed,
        "order": "adaptive",
        "grid": spec.to_mapping(),
        "adaptive": settings.to_mapping(),
        "dry_run": prof.dry_run,
        "profile_source": prof.source,
        "profile": prof.data,
        "n_trials": settings.max_trials,
        "estimated_rig_time_s": round(per_trial * settings.max_trials, 1),
        **extra,
    }


def sentinel_manifest(sentinel: SentinelSpec) -> dict[str, Any]:
    """The sentinel as the manifest keeps it; its chart designed now when the baseline is given,
    so an impossible ARL writes nothing."""
    entry = sentinel.to_mapping()
    if sentinel.baseline is not None:
        chart = design_chart(sentinel.baseline, sentinel.drop, sentinel.arl)
        entry["chart"] = {"p1": chart.p1, "h": chart.h, "arl_in_control": chart.arl()}
    return entry


def estimate_adaptive(prof: Profile, spec: GridSpec, settings: AdaptiveSettings, seed: int,
                      rigs: int | None = None) -> dict[str, Any]:
    """Trials and rig time of an adaptive sweep, by simulating it on the profile's outcome model;
    with `rigs`, the wall-clock time of that sweep as a shared run on that many rigs (`rig_schedule`)."""
    from flexflip_cli.adaptive.planner import simulate
    from flexflip_cli.rig import outcome_model

    sim = simulate(spec, settings.checked(spec), seed, outcome_model(prof))
    trials = [PlannedTrial(i, 0, 0, float(x), float(z), float(t)) for i, (x, z, t) in enumerate(sim.trials[:, :3])]
    last = sim.decisions[-1]
    rig_s = estimate_rig_time(prof, trials)
    out = {
        "n_trials": len(trials),
        "n_batches": len(sim.decisions) - 1,
        "estimated_rig_time_s": round(rig_s, 1),
        "outcome_model": prof.outcome_model,
        "reason": last.reason,
        "law": last.summary.to_json() if last.summary else None,
        "settings": settings.to_mapping(),
    }
    if rigs is not None:
        out["rigs"] = rig_schedule([len(d.configs) for d in sim.decisions], [d.choose_s for d in sim.decisions],
                                   rig_s / max(1, len(trials)), rigs)
    return out


def rig_schedule(batch_sizes: list[int], choose_s: list[float], trial_s: float, rigs: int) -> dict[str, Any]:
    """Wall-clock time of an adaptive shared run on `rigs` rigs, as workers run it today: a batch
    is planned (`choose_s`, on one worker, every rig waiting) only when the batch before it is
    done, and a batch of b trials of `trial_s` each takes ceil(b / rigs) trial times, its last
    round leaving rigs − (b mod rigs) rigs idle. `idle_fraction` is the share of the rigs' wall
    time spent waiting: at the last trials of each batch and while the next one is planned."""
    rounds = [math.ceil(b / rigs) for b in batch_sizes]
    wall = sum(choose_s) + trial_s * sum(rounds)
    busy = trial_s * sum(batch_sizes)
    return {
        "n": rigs,
        "wall_s": round(wall, 1),
        "trial_s": round(trial_s, 2),
        "planning_s": round(sum(choose_s), 1),
        "idle_fraction": round(1.0 - busy / (rigs * wall), 4) if wall > 0 else 0.0,
        "idle_at_batch_ends_s": round(trial_s * sum(r * rigs - b for r, b in zip(rounds, batch_sizes)), 1),
    }


def _one_repeat(spec: GridSpec) -> GridSpec:
    from dataclasses import replace

    return replace(spec, repeats=1)


def candidate_trials(spec: GridSpec) -> list[PlannedTrial]:
    """Every configuration an adaptive design on `spec` may choose, one trial each."""
    return plan_order(_one_repeat(spec), "serpentine", 0)


def adaptive_candidates(manifest: dict[str, Any]) -> list[PlannedTrial]:
    """Every configuration a run's adaptive design may choose; [] for a grid sweep."""
    return candidate_trials(GridSpec.from_mapping(manifest["grid"])) if manifest.get("adaptive") else []


def planner_for(store: RunStore, on_decision: Callable[[dict[str, Any]], None] | None = None) -> AdaptivePlanner | None:
    """The adaptive planner of a run made with --adaptive (rebuilt from its manifest); None otherwise."""
    settings = store.manifest.get("adaptive")
    if not settings:
        return None
    from flexflip_cli.adaptive.planner import AdaptivePlanner, AdaptiveSettings

    spec = GridSpec.from_mapping(store.manifest["grid"])
    sentinel = store.manifest.get("sentinel")
    return AdaptivePlanner(spec, AdaptiveSettings.from_mapping(settings), int(store.manifest.get("seed", 0)), on_decision,
                           SentinelSpec.from_mapping(sentinel) if sentinel else None)


def open_run(path: Path, confirm: Confirm | None = None) -> tuple[RunStore, Profile]:
    """Reopen a run to resume it; `confirm` is asked (with the trials left) before it is opened."""
    from flexflip_cli.stores.sqlite import MANIFEST, read_manifest, validate_manifest

    manifest = read_manifest(path)
    validate_manifest(manifest, Path(path) / MANIFEST)
    prof = profile_from_manifest(manifest["profile"], f"{path}/manifest.json", bool(manifest.get("dry_run")))
    check_preconditions(prof)
    if confirm is not None and not prof.is_mock:
        from flexflip_cli.analysis.status import read_status

        st = read_status(path)
        left = max(0, st.planned - st.done)
        per_trial = float(manifest.get("estimated_rig_time_s") or 0.0) / max(1, int(manifest.get("n_trials") or 1))
        confirm(prof, left, per_trial * left)
    return RunStore.open(path, sync=journal_sync(prof)), prof


def check_preconditions(prof: Profile) -> None:
    """Each real device's preconditions (a terminal for the operator judge, the serial port,
    the UR answering), before a run is created or reopened and before anything moves."""
    if prof.is_mock:
        return
    from flexflip_cli.backends.real import check_preconditions as check_devices

    check_devices(prof)


def run_stored(
    store: RunStore,
    prof: Profile,
    *,
    on_progress: Callable[[SweepProgress], None] | None = None,
    on_pause: Callable[[str], bool] | None = None,
    rig: Rig | None = None,
    control: StopControl | None = None,
    planner: Any = None,
    notify: str | None = None,
) -> SweepResult:
    """Run the remaining trials of an open run; the rig is safe and closed however it ends.

    Events go to the run's `events.jsonl` and, for pause / alarm / stop / abort / finish, to the
    notify command (`notify`, else the profile's `runner.on_event`), if there is one.
    """
    control = control or StopControl()
    on_event = sweep_events(store, prof, notify)
    try:
        # The stop signals are handled from before the devices come up, so a SIGTERM while the
        # rig connects (the UR connection check's child included) unwinds through their clean-up.
        with control.installed():
            rig = rig or build_rig(prof, int(store.manifest.get("seed", 0)))
            try:
                return Sweep(
                    store, prof, rig, control=control, on_progress=on_progress, on_pause=on_pause,
                    planner=planner, on_event=on_event, monitor=sentinel_monitor(store),
                ).run()  # fmt: skip
            finally:
                rig.close()
    finally:
        store.close()


def sentinel_monitor(store: RunStore) -> SentinelMonitor | None:
    """The run's sentinel monitor, rebuilt from the journal's sentinel trials; None without one."""
    spec = store.manifest.get("sentinel")
    if not spec:
        return None
    return SentinelMonitor.replay(SentinelSpec.from_mapping(spec), store.sentinel_history())


def sweep_events(store: RunStore, prof: Profile, notify: str | None = None) -> Callable[[Event], None]:
    """The event sinks of a sweep: the run's event log, then the notify command if any."""
    log = EventLog(store.path)
    runner_cfg = prof.section("runner")
    command = notify or runner_cfg.get("on_event") or ""
    notifier = None
    if command:
        timeout_s = runner_cfg.get("on_event_timeout_s") or DEFAULT_NOTIFY_TIMEOUT_S
        notifier = Notifier(command, timeout_s=timeout_s, run_dir=store.path, on_failure=log)
    return fan_out(log, notifier)


@contextmanager
def design_progress_display(
    enabled: bool = True,
) -> Iterator[tuple[Callable[[SweepProgress], None], Callable[[dict[str, Any]], None]]]:
    """An adaptive sweep's display: each batch's decision as one line, and a bar with the current
    95 % half-widths against their targets (the bar only on a terminal; the lines always)."""
    import time

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from flexflip_cli.adaptive.planner import decision_line, targets_text

    console = Console(stderr=True)
    fields = {"targets": "-"}
    if not enabled or not console.is_terminal:
        yield (lambda p: None), (lambda d: console.print(decision_line(d), markup=False, highlight=False, soft_wrap=True))
        return
    bar = Progress(
        TextColumn("[bold]adaptive"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("success {task.fields[success]}"),
        TextColumn("faults {task.fields[faults]}"),
        TextColumn("{task.fields[targets]}"),
        TimeElapsedColumn(),
        console=console,
        refresh_per_second=4,
        transient=False,
    )
    task = bar.add_task("adaptive", total=None, success="-", faults=0, targets="-")
    last = [0.0]

    def update(p: SweepProgress) -> None:
        now = time.monotonic()
        if now - last[0] < 0.1 and p.done < p.total:
            return
        last[0] = now
        judged = p.successes + p.failures
        rate = f"{p.successes}/{judged}" if judged else "-"
        bar.update(task, total=p.total, completed=p.done, success=rate, faults=p.faults, targets=fields["targets"])

    def decided(d: dict[str, Any]) -> None:
        bar.console.print(decision_line(d), markup=False, highlight=False, soft_wrap=True)
        fields["targets"] = targets_text(d)
        bar.update(task, targets=fields["targets"])

    with bar:
        yield update, decided
