"""Typed errors; each carries the exit code the CLI maps it to."""


class FlexflipError(Exception):
    """Base of every error flexflip reports as one line."""

    exit_code = 1


class InputError(FlexflipError):
    """Bad input from the user: options, files, profiles. Exit 2, nothing written."""

    exit_code = 2


class ProfileError(InputError):
    """A hardware profile that does not validate; the message names the key."""


class GridError(InputError):
    """A grid specification that cannot be enumerated."""


class StoreError(InputError):
    """A run directory that is missing, not a run, or already holds a run."""


class StoreUnavailable(FlexflipError):
    """A shared run store (PostgreSQL) that cannot be reached or went away. Exit 3."""

    exit_code = 3


class ClaimLost(StoreUnavailable):
    """This worker's lease on its trial was taken over: the trial is another worker's now."""


class SafetyError(InputError):
    """A planned pose or pressure outside the profile's limits."""


class StorageError(FlexflipError):
    """The disk failed a write: full, read-only, over quota, an I/O error. Exit 4.

    Nothing is left half-written (partial files are removed) and committed trials are kept; a
    sweep stopped by it is resumable once the disk is fixed.
    """

    exit_code = 4


class HardwareError(FlexflipError):
    """A device failed. Recoverable ones make the trial a `fault` and are retried."""

    exit_code = 3
    recoverable = True


class SafetyStop(HardwareError):
    """Protective or emergency stop, or a limit hit at run time: the sweep must stop."""

    recoverable = False


class LocalizationError(HardwareError):
    """The strip's tag was not found or its pose is implausible (a trial fault)."""


class Interrupted(BaseException):
    """A stop signal (SIGTERM, a second Ctrl-C): stop now; the run is resumable. Exit 130.

    Not an `Exception`, like KeyboardInterrupt: a driver's `except Exception` (which turns a
    library's own errors into HardwareError) must never take a stop for a device fault and let
    the trial be retried. Only the runner (to make the rig safe and record) and the CLI catch it.
    """

    exit_code = 130
