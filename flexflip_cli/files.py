"""Output files written whole or not at all, and OS write failures as one clear line.

Each output goes to a hidden temporary sibling (same directory, same suffix, so writers that
pick a format from the name still do) and is renamed into place once every output of the
command is complete; on any failure, a full disk or a signal included, the temporaries are
removed and nothing is left half-written.
"""

from __future__ import annotations

import errno
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from flexflip_cli.errors import StorageError

_WHY = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EFBIG: "the file is too large for this file system or limit",
    errno.EIO: "an I/O error",
}


def storage_error(exc: OSError, what: str) -> StorageError:
    """`cannot write X: the disk is full` from an OSError."""
    why = _WHY.get(exc.errno or -1) or exc.strerror or str(exc)
    return StorageError(f"cannot write {what}: {why}")


@contextmanager
def atomic_outputs(*targets: Path) -> Iterator[list[Path]]:
    """Yield one temporary path per target; rename them all into place when the block is done."""
    targets_ = [Path(t) for t in targets]
    token = secrets.token_hex(4)
    temps = [t.with_name(f".{t.stem}.{token}.partial{t.suffix}") for t in targets_]
    try:
        yield temps
        for tmp, target in zip(temps, targets_):
            os.replace(tmp, target)
    except OSError as exc:
        raise storage_error(exc, ", ".join(str(t) for t in targets_)) from None
    finally:
        for tmp in temps:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
            except OSError:
                pass  # best effort on a disk that is failing
