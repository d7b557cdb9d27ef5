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


@contextmanager
def atomic_directory(out_dir: Path, *, fresh: bool = False) -> Iterator[Path]:
    """Yield a hidden temporary sibling of `out_dir` to write a directory of outputs into; once the
    block is done, it becomes `out_dir` (or, if `out_dir` exists and not `fresh`, its files replace
    theirs there, one rename each). On any failure nothing is left: not the temporary, not
    `out_dir`, not the parents made for it. OS write failures become one StorageError line."""
    import shutil
    import tempfile

    from flexflip_cli.errors import StoreError

    out_dir = Path(out_dir)
    if fresh and (out_dir.exists() or out_dir.is_symlink()):
        raise StoreError(f"{out_dir} already exists; not overwriting it")
    made: list[Path] = []  # the parents made here, outermost last
    parent = out_dir.absolute().parent
    while not parent.exists():
        made.append(parent)
        parent = parent.parent
    tmp: Path | None = None
    try:
        out_dir.absolute().parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=out_dir.absolute().parent))
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # as mkdir would make it (mkdtemp's is private)
        try:
            yield tmp
        except StorageError as exc:  # from a writer inside: name the outputs, not the temporary
            raise StorageError(str(exc).replace(str(tmp), str(out_dir))) from None
        if not out_dir.exists():
            os.rename(tmp, out_dir)
            tmp = None
        else:
            for path in sorted(tmp.rglob("*")):
                if path.is_file():
                    target = out_dir / path.relative_to(tmp)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(path, target)
    except OSError as exc:
        _remove_made(tmp, made)
        raise storage_error(exc, str(out_dir)) from None
    except BaseException:
        _remove_made(tmp, made)
        raise
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


def _remove_made(tmp: Path | None, made: list[Path]) -> None:
    """Best effort on a disk that is failing: the temporary directory, then the parents made."""
    import shutil

    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    for parent in made:
        try:
            parent.rmdir()
        except OSError:
            pass
