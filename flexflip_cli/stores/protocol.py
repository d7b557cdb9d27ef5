"""The run-store interface: what a sweep, a worker and the adaptive planner ask of a run's journal,
wherever it lives — a run directory (`stores/sqlite.py`, one rig) or a shared PostgreSQL store
(`stores/postgres.py`, several rigs). The runner, the planner and the commands use this and only
this; what differs between the two (locks and transactions, claims under a lease, who else is
working) is inside each store. tests/test_store_contract.py holds both to every method here.

The verbs of the journal:

- create: `stores.create_store(where, manifest, plan)` — the run and its plan, in one commit;
- plan: `plan()` — every planned trial (batch number and sentinel flag kept), in run order;
- append a batch with its decision: `append_batch(number, trials, decision)` — the trials and the
  design's decision in one commit; False (and nothing written) if that batch number is taken;
- claim: `remaining_trials(plan, done)` — the trials this process is to run, in order; a shared
  store hands each out to one worker only, under a lease;
- mark: `begin_trial(i, rig_time_s)` — the trial now in progress (a crash during it is known);
- commit: `record_trial(row, rig_time_s)` — a trial's final row, written once;
  `record_attempt(...)` — an attempt that did not give the final row (fault, aborted);
- read trials and decisions: `read_trials()` (the analyses' frame), `judged_trials()` (what the
  design fits: success/failure, sentinel trials left out), `sentinel_history()`, `batches()`,
  `done_indices()`, `counts()`, `fault_attempts()`;
- state and heartbeat: `state()`, `set_status(status, ...)`, `heartbeat(rig_time_s)`;
- `close()`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Iterable, Protocol, runtime_checkable

if TYPE_CHECKING:
    import pandas as pd

    from flexflip_cli.grid import PlannedTrial
    from flexflip_cli.stores.sqlite import TrialRow


@runtime_checkable
class RunJournal(Protocol):
    """An open run's journal (see the module docstring for what each method promises)."""

    manifest: dict[str, Any]
    path: Any  # where the run is, as the commands print it (a run directory, or the shared run)

    def plan(self) -> list[PlannedTrial]: ...

    def append_batch(self, number: int, trials: list[PlannedTrial], decision: dict[str, Any]) -> bool: ...

    def remaining_trials(self, plan: list[PlannedTrial], done: set[int]) -> Iterable[PlannedTrial]: ...

    def begin_trial(self, trial_index: int, rig_time_s: float) -> None: ...

    def record_trial(self, row: TrialRow, rig_time_s: float) -> None: ...

    def record_attempt(self, trial_index: int, attempt: int, outcome: str, reason: str, started_at: str,
                       duration_s: float) -> None: ...

    def read_trials(self) -> pd.DataFrame: ...

    def judged_trials(self) -> list[tuple[float, float, float, int]]: ...

    def sentinel_history(self) -> list[tuple[int, bool]]: ...

    def batches(self) -> list[dict[str, Any]]: ...

    def done_indices(self) -> set[int]: ...

    def counts(self) -> dict[str, int]: ...

    def fault_attempts(self) -> dict[int, int]: ...

    def state(self) -> dict[str, str]: ...

    def set_status(self, status: str, **extra: Any) -> None: ...

    def heartbeat(self, rig_time_s: float) -> None: ...

    def close(self) -> None: ...
