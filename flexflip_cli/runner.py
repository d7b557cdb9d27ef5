"""The trial state machine and the sweep loop, with the devices injected.

One trial (DESIGN.md): safe start → localize → approach → fix → flex → judge → reset → record.
On any exception or signal the rig is made safe first (arm stopped, both regulators vented),
then the attempt is recorded, then the error goes on. Nothing here imports a hardware library.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Protocol

from flexflip_cli.backends.base import Arm, Judgement, StripFix, TrialContext
from flexflip_cli.backends.hw_config import pose_limit_problems
from flexflip_cli.errors import HardwareError, Interrupted, LocalizationError, SafetyError, SafetyStop
from flexflip_cli.events import Event
from flexflip_cli.geometry import Pose
from flexflip_cli.grid import PlannedTrial
from flexflip_cli.profile import PlanCheck, Profile
# The rig and the stop policy have modules of their own; their names are the runner's too.
from flexflip_cli.rig import Rig, build_mock_rig, outcome_model  # noqa: F401
from flexflip_cli.stop_control import DecisionStopped, StopControl, signals_held, stop_in  # noqa: F401

if TYPE_CHECKING:  # the journal is imported where a sweep runs, not where a plan is checked
    from flexflip_cli.stores.protocol import RunJournal as RunStore  # either store: SQLite or PostgreSQL


class PlannedBatch(Protocol):
    """A planner's answer: trials to append to the plan (none: the sweep is done) and the
    decision to keep with them in the journal."""

    number: int
    trials: list[PlannedTrial]
    decision: dict[str, Any]


class Planner(Protocol):
    """Asked by the sweep loop for its next batch whenever the plan has run out.

    The planner reads what it needs from the store (it must be able to answer from the journal
    alone, so a resumed run asks for, and gets, the same batch); the loop appends the batch and
    its decision in one commit and runs it like any planned trials. A batch without trials
    records the final decision and ends the sweep; None ends it with nothing more to record.
    `budget` is the most trials the planner will ever plan (the progress display's total).
    """

    @property
    def budget(self) -> int: ...

    def next_batch(self, store: RunStore) -> PlannedBatch | None: ...


@dataclass(frozen=True)
class SweepProgress:
    """What a progress display needs after each trial."""

    done: int
    total: int
    successes: int
    failures: int
    faults: int
    rig_time_s: float
    rig_s_per_trial: float
    last: PlannedTrial | None = None


@dataclass(frozen=True)
class SweepResult:
    """How a sweep ended: `finished`, `stopped` (first Ctrl-C), `alarm` (the sentinel) or `aborted`."""

    status: str
    done: int
    total: int
    counts: dict[str, int]
    rig_time_s: float
    wall_s: float
    message: str = ""


def check_plan(profile: Profile, plan: list[PlannedTrial], strip: Pose | None = None) -> PlanCheck:
    """Every target and approach pose (and the observe pose) against the profile's limits."""
    strip = strip or profile.nominal_strip()
    violations = [f"observe pose: {v}" for v in profile.pose_violations(profile.observe_pose(), "observe pose")]
    seen: set[tuple[float, float, float]] = set()
    for t in plan:
        key = (t.x_mm, t.z_mm, t.theta_deg)
        if key in seen:
            continue
        seen.add(key)
        pre, target = profile.target_poses(strip, *key)
        where = f"x={t.x_mm:g} z={t.z_mm:g} θ={t.theta_deg:g}"
        violations += profile.pose_violations(target, f"target {where}")
        violations += profile.pose_violations(pre, f"approach {where}")
    p = profile.pressures
    for name, value in (("p1", p.p1_mpa), ("p2", p.p2_mpa)):
        try:
            p.check(value, name)
        except SafetyError as exc:
            violations.append(str(exc))
    return PlanCheck(n_poses=2 * len(seen) + 1, violations=violations)


def estimate_rig_time(profile: Profile, plan: list[PlannedTrial]) -> float:
    """Seconds the real rig would take: the mock arm's moves and the profile's phase times.

    Every trial starts and ends at the observe pose, so its moves depend on its configuration
    only: each distinct configuration is moved through once and counted as often as planned.
    """
    from collections import Counter

    from flexflip_cli.backends.mock import MockArm, VirtualClock

    timing = profile.section("timing")
    arm_cfg = profile.section("arm")
    observe = profile.observe_pose()
    strip = profile.nominal_strip()
    fixed = timing["fix_s"] + timing["flex_s"] + timing["judge_s"] + timing["reset_s"]
    # The strip is found again every `relocalize_every` trials (Sweep.run_trial), from the first.
    localize_s = timing["localize_s"] * math.ceil(len(plan) / profile.section("runner")["relocalize_every"])
    clock = VirtualClock()
    arm = MockArm(clock, observe, overhead_s=timing["move_overhead_s"], record_calls=False)
    # The safe start's move to the observe pose (Sweep._safe_start), before the first trial.
    arm.move_to(observe, speed_mm_s=arm_cfg["speed_mm_s"], accel_mm_s2=arm_cfg["accel_mm_s2"])
    moves_s = clock.now() if plan else 0.0
    for (x_mm, z_mm, theta_deg), n in Counter((t.x_mm, t.z_mm, t.theta_deg) for t in plan).items():
        start_s = clock.now()
        pre, target = profile.target_poses(strip, x_mm, z_mm, theta_deg)
        _approach(arm, pre, target, arm_cfg)
        _retreat(arm, pre, observe, arm_cfg)  # back at the observe pose for the next one
        moves_s += n * (clock.now() - start_s)
    return moves_s + localize_s + fixed * len(plan)


def _approach(arm: Arm, pre: Pose, target: Pose, arm_cfg: dict[str, Any]) -> None:
    arm.move_to(pre, speed_mm_s=arm_cfg["speed_mm_s"], accel_mm_s2=arm_cfg["accel_mm_s2"])
    arm.move_to(target, speed_mm_s=arm_cfg["approach_speed_mm_s"], accel_mm_s2=arm_cfg["accel_mm_s2"])


def _retreat(arm: Arm, pre: Pose, observe: Pose, arm_cfg: dict[str, Any]) -> None:
    arm.move_to(pre, speed_mm_s=arm_cfg["approach_speed_mm_s"], accel_mm_s2=arm_cfg["accel_mm_s2"])
    arm.move_to(observe, speed_mm_s=arm_cfg["speed_mm_s"], accel_mm_s2=arm_cfg["accel_mm_s2"])


_CHANNEL_NAMES = {1: "channel 1", 2: "channel 2"}


@dataclass
class _TrialOutcome:
    judgement: Judgement
    tcp_mm: tuple[float, float, float] | None
    p1_readback: float | None
    p2_readback: float | None
    phases: dict[str, float] = field(default_factory=dict)


class Sweep:
    """Runs the remaining trials of a run on a rig, journalling each one."""

    def __init__(
        self,
        store: RunStore,
        profile: Profile,
        rig: Rig,
        *,
        control: StopControl | None = None,
        on_progress: Callable[[SweepProgress], None] | None = None,
        on_pause: Callable[[str], bool] | None = None,
        planner: Planner | None = None,
        on_event: Callable[[Event], None] | None = None,
        monitor: Any = None,
    ) -> None:
        self.store = store
        self.planner = planner
        self.profile = profile
        self.rig = rig
        self.control = control or StopControl()
        self.on_progress = on_progress or (lambda p: None)
        self._shows_progress = on_progress is not None  # no display: no progress record per trial
        self.on_pause = on_pause  # None: nobody to ask (no terminal), so a pause stops
        self.on_event = on_event or (lambda e: None)
        # The sentinel's monitor (sentinel.py): told each judged sentinel trial, it may alarm.
        self.monitor = monitor
        self._progress: tuple[int, int] = (0, 0)
        self._ended = ""  # the final status once recorded: no `abort` may follow its event
        self.arm_cfg = profile.section("arm")
        self.timing = profile.section("timing")
        self.runner_cfg = profile.section("runner")
        self.pressures = profile.pressures
        self.observe = profile.observe_pose()
        self.nominal_strip = profile.nominal_strip()
        # Read once, not per trial.
        self._relocalize_every = self.runner_cfg["relocalize_every"]
        self._readback_tolerance_mpa = profile.section("regulators")["readback_tolerance_mpa"]
        self._max_offset_mm = profile.section("strip")["max_offset_mm"]
        safety = profile.section("safety")
        self._pose_limits = (safety["workspace_min_mm"], safety["workspace_max_mm"], safety["table_z_mm"],
                             safety["min_tcp_height_mm"])  # fmt: skip
        ceiling = self.pressures.ceiling_mpa
        self._ceiling_mpa = ceiling if math.isfinite(ceiling) else -1.0  # not finite: every set goes to the check
        self._strip: StripFix | None = None
        self._since_localized = 0

    # --- one trial -----------------------------------------------------------------------

    def _localize(self) -> StripFix:
        frame = self.rig.camera.grab()
        fix = self.rig.localizer.locate(frame, self.rig.arm.read_pose())
        offset = fix.base_strip.distance_mm(self.nominal_strip)
        limit = self._max_offset_mm
        if offset > limit:
            raise LocalizationError(
                f"strip found {offset:.1f} mm from where the profile expects it (limit {limit:g} mm); put it back"
            )
        return fix

    def _check_targets(self, pre: Pose, target: Pose) -> None:
        arm, limits = self.rig.arm, self._pose_limits
        safe = {"approach": arm.is_pose_safe(pre), "target": arm.is_pose_safe(target)}
        if safe["approach"] and safe["target"] and not (
                pose_limit_problems(target.t_mm, *limits) or pose_limit_problems(pre.t_mm, *limits)):
            return  # the common case, without building messages
        problems = self.profile.pose_violations(target, "target") + self.profile.pose_violations(pre, "approach")
        problems += [f"{what}: outside the robot's safety limits" for what, ok in safe.items() if not ok]
        if problems:
            # The plan passed with the nominal strip: the strip must have moved. Never move.
            raise LocalizationError("; ".join(problems))

    def _may_command(self, what: str) -> None:
        """After a stop signal only stopping and venting may reach the rig, even if a driver
        somewhere took the signal for an error and carried on."""
        if self.control.abort_requested:
            raise Interrupted(f"interrupted: {what} refused after a stop signal; resume with --resume")

    def _set(self, channel: int, p_mpa: float) -> None:
        if self.control.abort_requested:
            self._may_command(f"pressure on channel {channel}")
        if not 0.0 <= p_mpa <= self._ceiling_mpa:  # NaN fails it too; the check says why
            self.pressures.check(p_mpa, _CHANNEL_NAMES.get(channel) or f"channel {channel}")
        self.rig.regulators.set_pressure(channel, p_mpa)

    def _readback(self, channel: int, expected_mpa: float) -> float | None:
        value = self.rig.regulators.read_pressure(channel)
        tol = self._readback_tolerance_mpa
        if value is not None and abs(value - expected_mpa) > tol:
            raise HardwareError(
                f"regulator {channel} reads {value:.3f} MPa, commanded {expected_mpa:.3f} MPa (tolerance {tol:g})"
            )
        return value

    def run_trial(self, t: PlannedTrial) -> _TrialOutcome:
        rig, timing = self.rig, self.timing
        now, sleep = rig.clock.now, rig.clock.sleep
        arm, regulators = rig.arm, rig.regulators
        t_start = now()

        regulators.vent()
        if self._strip is None or self._since_localized >= self._relocalize_every:
            self._strip = None
            self._strip = self._localize()
            self._since_localized = 0
        self._since_localized += 1
        t_localized = now()

        pre, target = self.profile.target_poses(self._strip.base_strip, t.x_mm, t.z_mm, t.theta_deg)
        self._check_targets(pre, target)
        if self.control.abort_requested:
            self._may_command("the approach")
        _approach(arm, pre, target, self.arm_cfg)
        tcp = arm.read_pose().t_mm
        t_moved = now()

        p1_mpa, p2_mpa = self.pressures.p1_mpa, self.pressures.p2_mpa
        self._set(1, p1_mpa)
        sleep(timing["fix_s"])
        p1 = self._readback(1, p1_mpa)
        t_fixed = now()

        self._set(2, p2_mpa)
        sleep(timing["flex_s"])
        p2 = self._readback(2, p2_mpa)
        t_flexed = now()

        judgement = rig.judge.judge(TrialContext(t.trial_index, t.x_mm, t.z_mm, t.theta_deg, target, self._strip))
        t_judged = now()

        # Vent finger #2 first so the strip, still held by finger #1, does not fly off.
        self._set(2, 0.0)
        self._set(1, 0.0)
        regulators.vent()
        sleep(timing["reset_s"])
        if self.control.abort_requested:
            self._may_command("the retreat")
        _retreat(arm, pre, self.observe, self.arm_cfg)
        t_reset = now()
        # float(f"{v:.4f}") is round(v, 4), the same float, without the printf that round() calls
        # (test_store_runner checks they agree); a trial rounds a dozen numbers.
        phases = {
            "localize": float(f"{t_localized - t_start:.4f}"), "move": float(f"{t_moved - t_localized:.4f}"),
            "fix": float(f"{t_fixed - t_moved:.4f}"), "flex": float(f"{t_flexed - t_fixed:.4f}"),
            "judge": float(f"{t_judged - t_flexed:.4f}"), "reset": float(f"{t_reset - t_judged:.4f}"),
        }  # fmt: skip
        tcp_mm = (float(f"{tcp[0]:.3f}"), float(f"{tcp[1]:.3f}"), float(f"{tcp[2]:.3f}"))
        return _TrialOutcome(judgement, tcp_mm, p1, p2, phases)

    # --- the loop --------------------------------------------------------------------------

    def _emit(self, kind: str, reason: str = "", **details: Any) -> None:
        done, total = self._progress
        from flexflip_cli.stores.sqlite import utc_now

        self.on_event(Event(kind, utc_now(), reason, {"done": done, "total": total, **details}))

    def run(self) -> SweepResult:
        """Run the remaining trials; however it ends, the journal's status says how, with a reason."""
        try:
            return self._run()
        except BaseException as exc:
            if self._ended:
                # The run ended and says so; a stop signal during its notification stops only that.
                if isinstance(exc, (Interrupted, KeyboardInterrupt)):
                    raise Interrupted(f"interrupted after the run was recorded as {self._ended}") from exc
                raise
            self._record_end(exc)
            raise

    def _record_end(self, exc: BaseException) -> None:
        """After an error: a final status and its reason in the journal, and an `abort` event."""
        from flexflip_cli.run_state import FINAL_STATES

        interrupted = isinstance(exc, (Interrupted, KeyboardInterrupt))
        reason = str(exc) or type(exc).__name__
        try:
            status = self.store.state().get("status", "")
            if status not in FINAL_STATES:
                status = "interrupted" if interrupted else "aborted"
            with self.control.critical():
                self.store.set_status(status, current_trial="", reason=reason)
        except Exception:  # noqa: BLE001 - a journal that cannot be written must not hide the error
            pass
        self._emit("abort", reason, status="interrupted" if interrupted else "aborted")

    def _run(self) -> SweepResult:
        from flexflip_cli.run_state import this_process
        from flexflip_cli.stores.sqlite import TrialRow, utc_now

        store, rig, control = self.store, self.rig, self.control
        wall0 = time.monotonic()
        plan = store.plan()
        done = store.done_indices()
        counts = {k: v for k, v in store.counts().items()}
        rig_time0 = float(store.state().get("rig_time_s") or 0.0)
        clock_offset = rig_time0 - rig.clock.now()
        self._recover_crashed_trial(done)
        fault_attempts = self._fault_attempts()
        consecutive = 0
        max_retries = self.runner_cfg["max_retries"]
        limit = self.runner_cfg["max_consecutive_faults"]
        remaining = store.remaining_trials(plan, done)
        n_done = len(done)
        status, message = "finished", ""
        planned_out = [self.planner is None]
        total = [len(plan) if self.planner is None else max(self.planner.budget, len(plan))]

        def pending() -> Iterable[PlannedTrial]:
            nonlocal status, message
            yield from remaining
            while self.planner is not None and not control.stop_requested:
                try:
                    with control.deciding():
                        batch = self.planner.next_batch(store)
                except BaseException as exc:
                    if stop_in(exc, DecisionStopped) is None:
                        raise
                    status, message = "stopped", "stopped while the next batch was chosen; resume with --resume"
                    return
                if batch is not None:
                    with control.critical():
                        store.append_batch(batch.number, batch.trials, batch.decision)
                    plan.extend(batch.trials)
                if batch is None or not batch.trials:
                    planned_out[0] = True
                    total[0] = len(plan)
                    return
                # The batch as the store hands it out: in plan order here; on a shared store, claimed
                # one by one by every worker (whichever of them planned it), until none is left.
                yield from store.remaining_trials(batch.trials, done)
        self._progress = (n_done, total[0])
        resuming = bool(done) or bool(fault_attempts) or store.state().get("status", "created") != "created"

        def rig_now() -> float:
            return rig.clock.now() + clock_offset

        def progress(last: PlannedTrial | None) -> None:
            if not self._shows_progress:
                return
            per = (rig_now() - rig_time0) / max(1, n_done - len(done)) if n_done > len(done) else 0.0
            self.on_progress(
                SweepProgress(
                    n_done, total[0], counts.get("success", 0), counts.get("failure", 0),
                    counts.get("fault", 0), rig_now(), per, last,
                )
            )  # fmt: skip

        with control.critical():
            store.set_status("running", reason="", **this_process().state_values())
        self._emit("resume" if resuming else "start", "", remaining=total[0] - n_done)
        self._safe_start()
        progress(None)
        try:
            for t in pending():
                if control.stop_requested:
                    status, message = "stopped", "stopped after the current trial; resume with --resume"
                    break
                outcome = ""  # stays empty if the trial ends as a fault
                while True:
                    attempt = fault_attempts.get(t.trial_index, 0)
                    started_at, t0, w0 = utc_now(), rig_now(), time.monotonic()
                    try:
                        with control.critical():
                            store.begin_trial(t.trial_index, t0)
                        out = self.run_trial(t)
                    except Interrupted:
                        self._record_interrupted(t, attempt, started_at, rig_now() - t0)
                        raise
                    except HardwareError as exc:
                        if control.abort_requested:
                            # A stop signal that reached a device as an error is still a stop.
                            self._record_interrupted(t, attempt, started_at, rig_now() - t0)
                            raise Interrupted("interrupted: rig made safe, trial recorded as aborted; resume with --resume") from exc
                        problems = rig.make_safe()
                        self._strip = None
                        consecutive += 1
                        reason = str(exc) + (f" (and: {'; '.join(problems)})" if problems else "")
                        fault_attempts[t.trial_index] = attempt + 1
                        final = exc.recoverable and attempt + 1 > max_retries
                        self._emit("fault", reason, trial_index=t.trial_index, attempt=attempt + 1, final=final)
                        with control.critical():
                            if final:
                                row = TrialRow(t, "fault", None, reason, started_at, rig_now() - t0,
                                               time.monotonic() - w0, attempt + 1)  # fmt: skip
                                store.record_trial(row, rig_now())
                                counts["fault"] = counts.get("fault", 0) + 1
                                n_done += 1
                            else:
                                store.record_attempt(t.trial_index, attempt + 1, "fault", reason, started_at, rig_now() - t0)
                        if problems:
                            raise SafetyStop(f"{reason}; the rig may not be safe") from exc
                        if not exc.recoverable:
                            with control.critical():
                                store.set_status("aborted", current_trial="")
                            raise
                        if consecutive >= limit:
                            why = f"{consecutive} consecutive faults, last: {reason}"
                            if self.runner_cfg["on_consecutive_faults"] == "pause" and self._pause(why):
                                consecutive = 0
                            else:
                                with control.critical():
                                    store.set_status("aborted", current_trial="")
                                raise HardwareError(f"sweep aborted after {why}; resume with --resume") from exc
                        if final:
                            break
                        if control.stop_requested:
                            break  # no retry after a stop: --resume runs this trial again
                        self._emit("retry", reason, trial_index=t.trial_index, attempt=attempt + 2)
                        continue
                    consecutive = 0
                    j = out.judgement
                    outcome = j.outcome
                    ended = rig_now()
                    row = TrialRow(
                        t, outcome, j.failure_mode, None if outcome == "success" else j.failure_mode,
                        started_at, ended - t0, time.monotonic() - w0, attempt + 1, out.tcp_mm,
                        out.p1_readback, out.p2_readback, out.phases, j.evidence or None,
                    )  # fmt: skip
                    with control.critical():
                        store.record_trial(row, ended)
                    counts[outcome] = counts.get(outcome, 0) + 1
                    n_done += 1
                    break
                self._progress = (n_done, total[0])
                progress(t)
                if t.sentinel:
                    alarm = self._watch_sentinel(t, outcome)
                    if alarm:
                        status, message = "alarm", alarm
                        break
        finally:
            rig.make_safe()
        # A sentinel alarm stops the run like a first Ctrl-C: `stopped`, with the alarm as reason.
        self._progress = (n_done, total[0])
        with control.critical():
            finished = n_done == len(plan) and planned_out[0]
            final = "finished" if finished else {"alarm": "stopped"}.get(status, status)
            store.set_status(final, current_trial="", rig_time_s=f"{rig_now():.3f}", reason=message)
            self._ended = final
        if not finished and status == "finished":
            status, message = "stopped", "stopped before the design was done; resume with --resume"
        self._emit("finish" if final == "finished" else "stop", message, counts=counts, rig_time_s=round(rig_now(), 3))
        return SweepResult(status, n_done, total[0], counts, rig_now(), time.monotonic() - wall0, message)

    def _record_interrupted(self, t: PlannedTrial, attempt: int, started_at: str, duration_s: float) -> None:
        """Safe first, then the attempt as `aborted`: the trial runs again on resume."""
        self.rig.make_safe()
        with self.control.critical():
            self.store.record_attempt(t.trial_index, attempt + 1, "aborted", "interrupted", started_at, duration_s)
            self.store.set_status("interrupted", current_trial="")

    def _watch_sentinel(self, t: PlannedTrial, outcome: str) -> str:
        """Tell the monitor a judged sentinel trial; on an alarm, pause or say why to stop."""
        if self.monitor is None or not t.sentinel or outcome not in ("success", "failure"):
            return ""
        alarm = self.monitor.observe(outcome == "success", t.trial_index)
        if alarm is None:
            return ""
        self._emit("alarm", alarm.message, trial_index=t.trial_index, sentinel=alarm.details)
        self.rig.make_safe()
        if self._pause(alarm.message):
            self.monitor.acknowledge()
            return ""
        return alarm.message

    def _pause(self, why: str) -> bool:
        """Ask to continue (the rig is safe); the journal says `paused` meanwhile."""
        if self.on_pause is None:
            return False
        with self.control.critical():
            self.store.set_status("paused", reason=why)
        self._emit("pause", why)
        go_on = self.on_pause(why)
        if go_on:
            with self.control.critical():
                self.store.set_status("running", reason="")
            self._emit("continue", "the operator chose to continue")
        return go_on

    def _safe_start(self) -> None:
        self.rig.regulators.vent()
        problems = self.profile.pose_violations(self.observe, "observe pose")
        if problems:
            raise SafetyError(problems[0])
        self._may_command("the move to the observe pose")
        self.rig.arm.move_to(self.observe, speed_mm_s=self.arm_cfg["speed_mm_s"], accel_mm_s2=self.arm_cfg["accel_mm_s2"])

    def _recover_crashed_trial(self, done: set[int]) -> None:
        """A trial that was in progress when the process ended is recorded as aborted, then rerun.

        A run directory's journal marks a trial in progress from the commit of the trial before
        it (stores/sqlite.py), so the marked trial may also have been about to start when the process
        ended: either way it is run again.
        """
        from flexflip_cli.stores.sqlite import utc_now

        current = self.store.state().get("current_trial", "")
        if current and int(current) not in done:
            with self.control.critical():
                self.store.record_attempt(int(current), 0, "aborted", "the sweep process ended during this trial", utc_now(), 0.0)

    def _fault_attempts(self) -> dict[int, int]:
        return self.store.fault_attempts()
