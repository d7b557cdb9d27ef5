"""A worker of a shared run: the ordinary sweep on one rig, started again where it was whenever
the run store comes back.

The runner is the single-rig runner, unchanged: limits checked before motion, safe state on any
error or signal, faults retried, the consecutive-fault policy. What this module adds:

- an interlock between the store and the rig: while the heartbeat cannot reach the store (or
  finds our lease taken over), the rig refuses its next motion, pressure or phase wait, so the
  trial stops at once and the runner makes the rig safe;
- a loop around the sweep: a lost store means rig safe, reconnect with backoff, go on. The trial
  in flight is committed exactly once or run again: the commit is one transaction guarded by the
  lease, and after a reconnect the worker reads whether it landed.
"""

from __future__ import annotations

import sys
import time
import zlib
from dataclasses import replace
from typing import Any, Callable

from flexflip_cli.errors import ClaimLost, StoreUnavailable
from flexflip_cli.geometry import Pose
from flexflip_cli.profile import Profile
from flexflip_cli.runner import Rig, StopControl, Sweep, SweepProgress, SweepResult, check_plan
from flexflip_cli.stores.postgres import SharedRun, SharedRunStore, lease_seconds
from flexflip_cli.stores.sqlite import RigIdentity


class _Interlocked:
    """Delegates to a device; the commanding calls first ask the interlock."""

    def __init__(self, inner: Any, check: Callable[[], None]) -> None:
        self._inner = inner
        self._check = check

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class InterlockedArm(_Interlocked):
    def move_to(self, pose: Pose, *, speed_mm_s: float, accel_mm_s2: float) -> None:
        self._check()
        self._inner.move_to(pose, speed_mm_s=speed_mm_s, accel_mm_s2=accel_mm_s2)


class InterlockedRegulators(_Interlocked):
    def set_pressure(self, channel: int, p_mpa: float) -> None:
        if p_mpa > 0:  # venting a channel is always allowed
            self._check()
        self._inner.set_pressure(channel, p_mpa)


class InterlockedClock(_Interlocked):
    """The rig's clock; a mock rig's phase waits can also take `real_time_factor` × their time."""

    def __init__(self, inner: Any, check: Callable[[], None], real_time_factor: float = 0.0) -> None:
        super().__init__(inner, check)
        self._factor = real_time_factor

    def now(self) -> float:
        return self._inner.now()

    def sleep(self, duration_s: float) -> None:
        self._check()
        self._inner.sleep(duration_s)
        if self._factor > 0 and duration_s > 0:
            time.sleep(duration_s * self._factor)
            self._check()


def interlock_rig(rig: Rig, check: Callable[[], None], real_time_factor: float = 0.0) -> Rig:
    """The same rig, refusing motion, pressure and phase waits while `check` raises."""
    return Rig(
        arm=InterlockedArm(rig.arm, check),
        regulators=InterlockedRegulators(rig.regulators, check),
        camera=rig.camera,
        localizer=rig.localizer,
        judge=rig.judge,
        clock=InterlockedClock(rig.clock, check, real_time_factor),
    )


def worker_seed(manifest_seed: int, worker_id: str) -> int:
    """Each worker's mock rig draws its own outcomes (the same seed on every rig would correlate them)."""
    return (int(manifest_seed) ^ zlib.crc32(worker_id.encode())) & 0x7FFFFFFF


def open_worker(ref: SharedRun, prof: Profile, *, notify: Callable[[str], None] | None = None) -> SharedRunStore:
    """Join a shared run with this profile: check the whole plan against its limits, then register.

    Bad input (unknown run, a profile whose limits refuse part of the plan) writes nothing.
    """
    from flexflip_cli.errors import SafetyError

    notify = notify or (lambda msg: print(msg, file=sys.stderr))
    store = SharedRunStore(ref, RigIdentity.of(prof.data), 1.0, notify=notify)
    try:
        # An adaptive run's later batches may choose any candidate of its grid: check them all now.
        from flexflip_cli.sweeps import adaptive_candidates

        plan = store.plan() + adaptive_candidates(store.manifest)
        check = check_plan(prof, plan)
        if not check.ok:
            raise SafetyError(
                f"{len(check.violations)} limit violation(s) of this profile in the shared plan, first: "
                f"{check.violations[0]} (see `flexflip plan`)"
            )
        n = max(1, int(store.manifest.get("n_trials") or len(plan)))
        per_trial_s = float(store.manifest.get("estimated_rig_time_s") or 0.0) / n
        store.lease_s = lease_seconds(prof.section("runner"), per_trial_s)
        store.accepts = lambda t: next(iter(check_plan(prof, [t]).violations), None)
        store.register()
    except BaseException:
        store.close()
        raise
    return store


def _asked_to_stop(control: StopControl, notify: Callable[[str], None]) -> None:
    """`flexflip stop --store` reached this worker (its heartbeat read it): a first Ctrl-C's stop."""
    if not control.stop_requested:
        control.request_stop()
        notify("flexflip: asked to stop (flexflip stop): finishing the current trial, then stopping")


def run_worker(
    store: SharedRunStore,
    prof: Profile,
    rig: Rig,
    *,
    control: StopControl | None = None,
    on_progress: Callable[[SweepProgress], None] | None = None,
    on_pause: Callable[[str], bool] | None = None,
    notify: Callable[[str], None] | None = None,
    real_time_factor: float = 0.0,
    planner: Any = None,
) -> SweepResult:
    """Work the shared run until no trial is left (or a stop); the rig is safe and closed however it ends.

    With the planner of an adaptive run, the worker whose queue runs dry plans the next batch
    (see `SharedRunStore.append_batch`), so the run goes on as long as any worker does."""
    control = control or StopControl()
    notify = notify or (lambda msg: print(msg, file=sys.stderr))
    store.notify = notify
    store.should_stop = lambda: control.stop_requested
    store.on_stop_request = lambda: _asked_to_stop(control, notify)
    guarded = interlock_rig(rig, store.check_link, real_time_factor)
    monitor = None
    if store.manifest.get("sentinel"):  # one chart for every rig: the store's sentinel trials
        from flexflip_cli.sentinel import SentinelSpec, SharedChart

        monitor = SharedChart(SentinelSpec.from_mapping(store.manifest["sentinel"]), store.sentinel_history)
    wall0 = time.monotonic()
    try:
        with control.installed():
            while True:
                try:
                    result = Sweep(store, prof, guarded, control=control, on_progress=on_progress, on_pause=on_pause,
                                   planner=planner, monitor=monitor).run()
                except StoreUnavailable as exc:
                    problems = rig.make_safe()  # the runner did it too; once more costs nothing
                    notify(f"flexflip: {exc}; rig made safe" + (f" (but: {'; '.join(problems)})" if problems else ""))
                    if not isinstance(exc, ClaimLost):
                        store.reconnect(should_give_up=lambda: control.stop_requested)
                    continue
                break
        # The runner counted what it saw; the run's totals are in the store.
        # The plan is the store's: an adaptive run's batches may have been planned by other workers.
        counts, done, own, total = store.counts(), len(store.done_indices()), store.own_count(), len(store.plan())
        status, message = "finished", f"{own} trial(s) by this rig"
        if result.status == "alarm":
            status, message = "alarm", f"{result.message.replace('resume with --resume', 'start the worker again to go on')}"
        elif control.stop_requested and done < total:
            status, message = "stopped", f"stopped after the current trial ({own} by this rig); start the worker again to go on"
        return replace(result, status=status, done=done, total=total, counts=counts, message=message,
                       wall_s=time.monotonic() - wall0)
    finally:
        try:
            rig.close()
        finally:
            store.close()
