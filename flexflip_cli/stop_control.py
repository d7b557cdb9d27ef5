"""What a stop signal does: to a sweep, Ctrl-C once finishes the trial, twice (or SIGTERM) stops
now; to the process, outside a sweep, it unwinds and exits 130 at any moment.

`ProcessSignals` is the process's handler from its first line (entry.py), and `run_command` /
`exit_now` turn whatever a signal did into exit 130 with one line. `StopControl` installs the
handlers for a sweep over them; `signals_held` (the rig's safing) and
`StopControl.critical` (each journal write) hold an immediate stop back until their block is
done, so a signal never cuts a stop, a vent or a commit short.
"""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager
from typing import Any, Callable, Iterator

from flexflip_cli.errors import Interrupted

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class ProcessSignals:
    """The process's SIGINT / SIGTERM handler: raise `Interrupted` once, then only count."""

    def __init__(self) -> None:
        self.caught = 0
        self.quiet = False  # set once the exit code is being decided: nothing may raise then
        # The stop raised where Python cannot pass it on (a weakref callback, a `__del__`, an
        # import's lock clean-up): it is reported there as "ignored", so it is held here instead.
        self.swallowed: Interrupted | None = None

    def __call__(self, signum: int, frame: Any) -> None:
        self.caught += 1
        if self.quiet or self.caught > 1:
            return
        self.quiet = True  # the clean-up this starts must not be cut short by the next one
        raise Interrupted("terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted (Ctrl-C)")

    def _unraisable(self, unraisable: Any) -> None:
        """sys.unraisablehook: a stop that landed in a callback is kept, not printed."""
        stop = stop_in(unraisable.exc_value)
        if stop is None:
            _DEFAULT_UNRAISABLE_HOOK(unraisable)
            return
        if self.swallowed is None:
            self.swallowed = stop if isinstance(stop, Interrupted) else Interrupted("interrupted (Ctrl-C)")

    def raise_swallowed(self) -> None:
        """Raise the stop a callback swallowed, if one did: called where the command can still
        act on it (a sweep, before its first trial)."""
        stop, self.swallowed = self.swallowed, None
        if stop is not None:
            raise stop

    @classmethod
    def installed(cls) -> ProcessSignals:
        """The handler in place (main thread), installed now if it is not yet."""
        current = signal.getsignal(signal.SIGINT)
        if isinstance(current, cls):
            return current
        handler = cls()
        for signum in STOP_SIGNALS:
            signal.signal(signum, handler)
        sys.unraisablehook = handler._unraisable
        return handler


_DEFAULT_UNRAISABLE_HOOK = sys.unraisablehook


def run_command(command: Callable[[], int], signals: ProcessSignals) -> int:
    """The exit code of `command`, or 130 if a stop signal reached the process at any moment."""
    try:
        try:
            code = command()
        finally:
            signals.quiet = True  # a signal before this line raises here, and is caught below
    except BaseException as exc:
        stop = stop_in(exc)
        if stop is None:
            raise
        print(f"flexflip: error: {stop}", file=sys.stderr)
        return Interrupted.exit_code
    return _late(code, signals.caught > 0)


def stop_in(exc: BaseException | None, kinds: Any = (Interrupted, KeyboardInterrupt)) -> BaseException | None:
    """The stop signal's exception, `exc` itself or the one it was raised from: a signal can land
    where Python wraps what is raised (a class body's `__set_name__` makes it a RuntimeError)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, kinds):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _late(code: int, signalled: bool) -> int:
    """A stop signal once the command was done still makes the exit 130, said in one line."""
    if signalled and code != Interrupted.exit_code:
        print("flexflip: error: interrupted as the command ended", file=sys.stderr)
        return Interrupted.exit_code
    return code


def exit_now(code: int, signals: ProcessSignals) -> None:
    """Leave with `code`, or 130 if a stop signal came up to this instant, skipping the
    interpreter's finalization (every command has closed what it opened; only the standard
    streams are left to flush): a signal during those last tens of milliseconds would otherwise
    be lost, or be taken by the default action."""
    import os

    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # from here a signal waits, and is seen below
    code = _late(code, signals.caught > 0 or bool(set(signal.sigpending()) & set(STOP_SIGNALS)))
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`), a closed stream
            pass
    os._exit(code)


class DecisionStopped(BaseException):
    """A first Ctrl-C while the next batch was being chosen: stop now, as after a trial.

    A BaseException, like Interrupted, so no `except Exception` in the planner takes it."""


# The StopControl whose handlers are installed, if any: `signals_held` defers its immediate stop.
_ACTIVE_CONTROL: StopControl | None = None


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold an immediate stop (second Ctrl-C, SIGTERM) until the block is done.

    Python runs signal handlers in the main thread whichever thread the signal reached, so
    blocking the signal in one thread is not enough; the installed StopControl defers instead.
    """
    control = _ACTIVE_CONTROL
    if control is None:
        yield
        return
    with control.critical():
        yield


class StopControl:
    """Ctrl-C policy: the first finishes the current trial and stops; the second stops now.

    SIGTERM stops now. While a journal write is in progress (`critical`), an immediate stop is
    held back until the write has committed, so no row is ever half-recorded.
    """

    def __init__(self, notify: Callable[[str], None] | None = None) -> None:
        self.stop_requested = False
        self.abort_requested = False
        self._critical = 0
        self._pending = False  # an immediate stop held back by a critical section
        self._notify = notify or (lambda msg: print(msg, file=sys.stderr))
        self._section = _CriticalSection(self)
        self._deciding = False  # choosing the next batch: no trial to finish, so a stop ends it now

    def request_stop(self) -> None:
        self.stop_requested = True

    def request_abort(self) -> None:
        if self.abort_requested:
            # Already stopping now: a further signal must not cut short the safing that follows.
            self._notify("flexflip: already stopping; making the rig safe and recording the run")
            return
        self.abort_requested = True
        if self._critical == 0:
            raise Interrupted("interrupted: stopping now, rig made safe; resume with --resume")
        self._pending = True

    def _on_sigint(self, signum: int, frame: Any) -> None:
        if not self.stop_requested:
            self.stop_requested = True
            if self._deciding and self._critical == 0:
                self._notify("flexflip: stopping (the next batch was being chosen; no trial was running)")
                raise DecisionStopped()
            self._notify("flexflip: finishing the current trial, then stopping (Ctrl-C again to stop now)")
            return
        self.request_abort()

    @contextmanager
    def deciding(self) -> Iterator[None]:
        """A block choosing the next batch: a first Ctrl-C in it raises DecisionStopped at once
        (there is no trial to finish first), instead of waiting for the decision to be made."""
        self._deciding = True
        try:
            yield
        finally:
            self._deciding = False

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self.stop_requested = True
        self.request_abort()

    @contextmanager
    def installed(self) -> Iterator[StopControl]:
        """Install the handlers for the duration of a sweep (main thread only)."""
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        global _ACTIVE_CONTROL
        old_int = signal.signal(signal.SIGINT, self._on_sigint)
        old_term = signal.signal(signal.SIGTERM, self._on_sigterm)
        previous, _ACTIVE_CONTROL = _ACTIVE_CONTROL, self
        try:
            if isinstance(old_int, ProcessSignals):
                old_int.raise_swallowed()  # a stop lost in a callback before the sweep began
            yield self
        finally:
            _ACTIVE_CONTROL = previous
            signal.signal(signal.SIGINT, old_int)
            signal.signal(signal.SIGTERM, old_term)

    def critical(self) -> _CriticalSection:
        """A block during which an immediate stop is held back (blocks may nest)."""
        return self._section

    def _enter_critical(self) -> None:
        self._critical += 1

    def _leave_critical(self, failed: bool) -> None:
        self._critical -= 1
        # An error leaving the block goes on as it is; a held stop acts at the next clean exit.
        if self._critical == 0 and self._pending and not failed:
            self._pending = False
            raise Interrupted("interrupted: rig made safe; resume with --resume")


class _CriticalSection:
    """`StopControl.critical()`: a plain context manager, entered twice per trial (a generator-
    based one would cost more than the rest of the bookkeeping of a mock trial)."""

    __slots__ = ("_control",)

    def __init__(self, control: StopControl) -> None:
        self._control = control

    def __enter__(self) -> None:
        self._control._critical += 1  # `_enter_critical`, inline

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        control = self._control
        if control._pending or control._critical != 1:
            control._leave_critical(exc_type is not None)
        else:
            control._critical = 0  # the common case of `_leave_critical`: nothing held back
