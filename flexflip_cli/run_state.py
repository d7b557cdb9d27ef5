"""Who owns a run and whether it is still alive: the `state` that `flexflip status` reports.

The journal's `state` table holds the status the sweep wrote last (`created`, `running`,
`paused`, `finished`, `stopped`, `aborted`, `interrupted`), the owner (host, pid and the
process's start time) and `updated_at`, which every per-trial state write refreshes: that is
the heartbeat, so watching a run costs the sweep no extra commit.

A run whose journal says `created`, `running` or `paused` but whose owner is gone reads as
`stopped` with `process_gone` set. On the owner's host that is decided exactly: the pid is not
alive, or it is alive but started at another time (the pid was reused). From another host only
the heartbeat can tell: it is stale when older than `stale_after_s(...)`.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

LIVE_STATES = frozenset({"created", "running", "paused"})
FINAL_STATES = frozenset({"finished", "stopped", "aborted", "interrupted"})

# From another host a run is taken for dead when its heartbeat is older than this, or than this
# many of its own trials (a trial writes the heartbeat twice), whichever is longer.
STALE_MIN_S = 300.0
STALE_TRIALS = 20


@dataclass(frozen=True)
class Owner:
    """The process that runs a sweep: host name, pid, and its start time (s since the epoch)."""

    host: str
    pid: int
    started: float

    def state_values(self) -> dict[str, str]:
        return {"owner_host": self.host, "owner_pid": str(self.pid), "owner_started": f"{self.started:.3f}"}

    @classmethod
    def from_state(cls, state: dict[str, str]) -> Owner | None:
        try:
            return cls(state["owner_host"], int(state["owner_pid"]), float(state["owner_started"]))
        except (KeyError, ValueError):
            return None

    def to_json(self) -> dict[str, Any]:
        started = datetime.fromtimestamp(self.started, timezone.utc).isoformat(timespec="seconds")
        return {"host": self.host, "pid": self.pid, "started_at": started}


def process_start_time(pid: int) -> float | None:
    """When process `pid` of this host started (s since the epoch); None if there is none, or
    only its zombie (killed, not yet reaped by its parent: it runs nothing any more)."""
    import psutil

    try:
        proc = psutil.Process(pid)
        with proc.oneshot():
            return None if proc.status() == psutil.STATUS_ZOMBIE else proc.create_time()
    except (psutil.NoSuchProcess, psutil.ZombieProcess):
        return None
    except psutil.AccessDenied:
        return float("nan")  # alive, but its start time is hidden from us


def this_process() -> Owner:
    import os

    pid = os.getpid()
    return Owner(socket.gethostname(), pid, process_start_time(pid) or 0.0)


def owner_alive(owner: Owner) -> bool:
    """Same host only: the owner's pid runs and started when the owner did (not a reused pid)."""
    started = process_start_time(owner.pid)
    if started is None:
        return False
    if started != started:  # NaN: alive and not ours to inspect; assume it is the owner
        return True
    return abs(started - owner.started) < 1.0


def _parse_time(text: str) -> datetime | None:
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except (ValueError, AttributeError):
        return None
    return t if t.tzinfo else t.replace(tzinfo=timezone.utc)


def stale_after_s(rig_s_per_trial: float | None) -> float:
    """Heartbeat age (s) past which a run owned by another host is taken for dead."""
    return max(STALE_MIN_S, STALE_TRIALS * (rig_s_per_trial or 0.0))


@dataclass(frozen=True)
class Liveness:
    """The derived state of a run: the journal's status, or `stopped` if its owner is gone."""

    state: str
    journal_status: str
    owner: Owner | None
    heartbeat_at: str
    process_gone: bool
    reason: str

    @property
    def final(self) -> bool:
        return self.state in FINAL_STATES

    def describe(self) -> str:
        if self.process_gone:
            return f"stopped (process gone since {self.heartbeat_at or 'an unknown time'})"
        if self.final and self.reason:
            return f"{self.state} ({self.reason})"
        return self.state

    def to_json(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "journal_status": self.journal_status,
            "owner": self.owner.to_json() if self.owner else None,
            "heartbeat_at": self.heartbeat_at or None,
            "process_gone": self.process_gone,
            "gone_since": self.heartbeat_at if self.process_gone else None,
            "reason": self.reason or None,
        }


def judge_liveness(
    state: dict[str, str], rig_s_per_trial: float | None = None, *, now: datetime | None = None
) -> Liveness:
    """The state a reader should report, from the journal's `state` table."""
    status = state.get("status", "unknown")
    owner = Owner.from_state(state)
    heartbeat = state.get("updated_at", "")
    gone = False
    if status in LIVE_STATES and owner is not None:
        if owner.host == socket.gethostname():
            gone = not owner_alive(owner)
        elif status != "paused":  # a pause writes no heartbeat: only the owner's host can tell
            beat = _parse_time(heartbeat)
            age = ((now or datetime.now(timezone.utc)) - beat).total_seconds() if beat else None
            gone = age is not None and age > stale_after_s(rig_s_per_trial)
    return Liveness(
        state="stopped" if gone else status,
        journal_status=status,
        owner=owner,
        heartbeat_at=heartbeat,
        process_gone=gone,
        reason=state.get("reason", ""),
    )
