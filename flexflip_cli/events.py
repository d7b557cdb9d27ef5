"""What a sweep tells the world as it goes: events, the run's `events.jsonl`, a notify command.

Every event is one JSON object: `event` (its kind), `time` (UTC, ISO 8601), `reason`, and the
progress then (`done`, `total`), plus what the kind carries (`trial_index`, `attempt`, ...).
Kinds: start, resume, fault, retry, pause, continue, alarm, stop, abort, finish, and
notify_failed (the notify command failed; never fatal).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from flexflip_cli.errors import Interrupted

EVENTS_FILE = "events.jsonl"
KINDS = ("start", "resume", "fault", "retry", "pause", "continue", "alarm", "stop", "abort", "finish", "notify_failed")
# The events worth waking someone for: the sweep stopped, or waits for a person.
NOTIFY_KINDS = frozenset({"pause", "alarm", "stop", "abort", "finish"})
DEFAULT_NOTIFY_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class Event:
    """One thing that happened to a sweep, at `time` (UTC ISO 8601)."""

    kind: str
    time: str
    reason: str = ""
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"event": self.kind, "time": self.time, "reason": self.reason, **self.details}


class EventLog:
    """Appends each event to `<run>/events.jsonl` as one line, flushed before it returns."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / EVENTS_FILE

    def __call__(self, event: Event) -> None:
        line = (json.dumps(event.to_json(), default=str, ensure_ascii=False) + "\n").encode("utf-8")
        try:
            # Opened per event: a line is whole on disk before the sweep goes on, and an event
            # log that cannot be written (disk full) never stops the sweep; the journal rules.
            with open(self.path, "a+b") as f:
                if f.seek(0, os.SEEK_END) > 0:
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":
                        # A torn last line (a kill mid-write): end it, or this event joins it.
                        line = b"\n" + line
                f.write(line)
                f.flush()
        except OSError as exc:
            print(f"flexflip: warning: cannot append to {self.path}: {exc.strerror}", file=sys.stderr)


_EVENT_START = '{"event": '


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    """The events of a run, oldest first. A torn line (from a kill) is skipped, and only it: an
    event that a writer without the torn-line check appended onto it is still read."""
    path = Path(run_dir) / EVENTS_FILE
    if not path.is_file():
        return []
    decoder = json.JSONDecoder()
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            out.append(json.loads(line))
            continue
        except json.JSONDecodeError:
            pass
        at = line.find(_EVENT_START, 1)
        while at > 0:
            try:
                event, end = decoder.raw_decode(line, at)
            except json.JSONDecodeError:
                event, end = None, -1
            if isinstance(event, dict) and not line[end:].strip():
                out.append(event)
                break
            at = line.find(_EVENT_START, at + 1)
    return out


class Notifier:
    """Runs a shell command for the events in NOTIFY_KINDS with the event as JSON on stdin.

    The command runs in a process group of its own, under a timeout (the whole group is killed
    then); only the last NOTIFY_OUTPUT_LIMIT bytes of its stderr are kept, and once the shell has
    exited the sweep does not wait for whatever it left holding its output. A stop signal
    (SIGTERM, a second Ctrl-C) during a notification kills the group at once. A failure goes to
    `on_failure` (the event log) and one stderr line, and never reaches the sweep.
    """

    def __init__(
        self,
        command: str,
        *,
        timeout_s: float = DEFAULT_NOTIFY_TIMEOUT_S,
        run_dir: Path | None = None,
        on_failure: Callable[[Event], None] | None = None,
        kinds: Iterable[str] = NOTIFY_KINDS,
    ) -> None:
        self.command = command
        self.timeout_s = timeout_s
        self.run_dir = run_dir
        self.on_failure = on_failure or (lambda e: None)
        self.kinds = frozenset(kinds)

    def __call__(self, event: Event) -> None:
        if event.kind not in self.kinds:
            return
        body = {**event.to_json(), "run": str(self.run_dir) if self.run_dir else None}
        try:
            problem = self._run(json.dumps(body, default=str, ensure_ascii=False) + "\n")
        except (KeyboardInterrupt, Interrupted):
            self._failed(event, f"{self.command!r} killed, with its process group, by the stop signal")
            raise
        if problem:
            self._failed(event, problem)

    def _failed(self, event: Event, problem: str) -> None:
        from flexflip_cli.stores.sqlite import utc_now

        print(f"flexflip: warning: notify command failed for the {event.kind} event: {problem}", file=sys.stderr)
        self.on_failure(Event("notify_failed", utc_now(), problem, {"for_event": event.kind, "command": self.command}))

    def _run(self, payload: str) -> str:
        """Run the command once; '' if it succeeded, else what went wrong."""
        try:
            proc = subprocess.Popen(
                self.command, shell=True, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE, start_new_session=True,
            )  # fmt: skip
        except OSError as exc:
            return f"cannot start {self.command!r}: {exc.strerror}"
        assert proc.stdin is not None and proc.stderr is not None
        try:
            returncode, tail = _watch(proc, payload.encode(), time.monotonic() + self.timeout_s)
        except BaseException:
            _kill_group(proc)
            raise
        finally:
            proc.stdin.close()
            proc.stderr.close()
        last = tail.decode("utf-8", errors="replace").strip().splitlines()[-1:] or [""]
        said = f": {last[0][:200]}" if last[0] else ""
        if returncode is None:
            return f"{self.command!r} did not finish within {self.timeout_s:g} s (killed, with its process group){said}"
        if returncode != 0:
            return f"{self.command!r} exited with {returncode}{said}"
        return ""


# What a notify command's stderr may hold in memory: the reason quotes its last line.
NOTIFY_OUTPUT_LIMIT = 64 * 1024
# How long output is still read after the shell exited (from what it left running in the background).
_AFTER_EXIT_S = 0.2
_POLL_S = 0.05


def _watch(proc: subprocess.Popen, payload: bytes, deadline: float) -> tuple[int | None, bytes]:
    """Feed `payload` to the command and keep the tail of its stderr until it exits (its exit
    status) or the deadline passes (None: its process group is killed)."""
    import selectors

    stdin, stderr = proc.stdin, proc.stderr
    assert stdin is not None and stderr is not None
    os.set_blocking(stdin.fileno(), False)
    os.set_blocking(stderr.fileno(), False)
    tail = bytearray()
    with selectors.DefaultSelector() as sel:
        sel.register(stderr, selectors.EVENT_READ)
        if payload:
            sel.register(stdin, selectors.EVENT_WRITE)
        else:
            stdin.close()
        exited_at: float | None = None
        while True:
            now = time.monotonic()
            if proc.poll() is not None:
                exited_at = exited_at or now
                if not sel.get_map() or now - exited_at >= _AFTER_EXIT_S:
                    return proc.returncode, bytes(tail)
            elif now >= deadline:
                _kill_group(proc)
                return None, bytes(tail)
            for key, _ in sel.select(min(_POLL_S, max(0.0, deadline - now))):
                if key.fileobj is stdin:
                    try:
                        payload = payload[os.write(stdin.fileno(), payload):]
                    except BrokenPipeError:
                        payload = b""  # it does not read its stdin: its own business
                    if not payload:
                        sel.unregister(stdin)
                        stdin.close()
                    continue
                chunk = os.read(stderr.fileno(), NOTIFY_OUTPUT_LIMIT)
                if not chunk:
                    sel.unregister(stderr)
                    continue
                tail += chunk
                if len(tail) > NOTIFY_OUTPUT_LIMIT:
                    del tail[:-NOTIFY_OUTPUT_LIMIT]


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the command's process group (it leads it) and reap the shell."""
    import signal

    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(timeout=1.0)
    except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL is not ignored
        pass


def fan_out(*sinks: Callable[[Event], None] | None) -> Callable[[Event], None]:
    """One callback that hands an event to every sink in turn; one sink's failure stops none."""
    live = [s for s in sinks if s is not None]

    def emit(event: Event) -> None:
        for sink in live:
            try:
                sink(event)
            except Exception as exc:  # noqa: BLE001 - telling the world must never stop a sweep
                print(f"flexflip: warning: event {event.kind} not delivered: {exc}", file=sys.stderr)

    return emit
