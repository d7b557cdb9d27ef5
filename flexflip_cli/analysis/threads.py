"""One BLAS thread for the fitting code (its matrices have a few thousand rows at most), and a
second thread for numpy passes that can run side by side."""

from __future__ import annotations

import functools
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")
S = TypeVar("S")

_inside = threading.local()
_controller: tuple[int, object] | None = None  # (len(sys.modules) when made, ThreadpoolController)


def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries, made again only when modules
    have been imported since (a new library can only come with one): making it scans every
    loaded shared object, which cost 1–4 ms a time, paid by every fitting call."""
    global _controller
    if _controller is None or _controller[0] != len(sys.modules):
        from threadpoolctl import ThreadpoolController

        _controller = (len(sys.modules), ThreadpoolController())
    return _controller[1]


def one_blas_thread(fn: Callable[P, R]) -> Callable[P, R]:
    """Run `fn` with OpenBLAS (or MKL) limited to one thread.

    The band model's optimiser and its products are far too small to split; with the default of
    a thread per core each BLAS call wakes threads that then spin, and on a machine busy with
    other work that doubled the time of a fit (L-BFGS-B's own small BLAS calls most of all).
    A call made inside another (fit_report → band_fit → …) runs under the outer call's limit.
    """

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        if getattr(_inside, "limited", False):
            return fn(*args, **kwargs)
        _inside.limited = True
        try:
            with _blas_controller().limit(limits=1, user_api="blas"):
                return fn(*args, **kwargs)
        finally:
            _inside.limited = False

    return wrapper


_pool: ThreadPoolExecutor | None = None
_POOL_PREFIX = "flexflip-fit"


def _forget_pool() -> None:
    """A forked child has none of its parent's threads: it makes a pool of its own."""
    global _pool
    _pool = None


os.register_at_fork(after_in_child=_forget_pool)


def side_by_side(first: Callable[[], R], second: Callable[[], S]) -> tuple[R, S]:
    """(first(), second()), second on another thread while first runs on this one.

    For numpy passes over large arrays, which release the GIL: on two cores the two run at
    once. An exception in either reaches the caller. Called from that other thread itself,
    the two run one after the other (a one-thread pool cannot wait on itself).
    """
    global _pool
    if threading.current_thread().name.startswith(_POOL_PREFIX):
        return first(), second()
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=_POOL_PREFIX)
    later = _pool.submit(second)
    try:
        done = first()
    except BaseException:
        later.exception()  # the other half finishes before the error leaves
        raise
    return done, later.result()


def in_halves(fn: Callable[[slice], R], n: int, min_rows: int = 1 << 18) -> list[R]:
    """[fn(first half), fn(second half)] of n rows (`side_by_side`); one call fn(all rows)
    below 2 · min_rows. Each half's arrays also stay nearer the cache."""
    if n < 2 * min_rows:
        return [fn(slice(0, n))]
    return list(side_by_side(lambda: fn(slice(0, n // 2)), lambda: fn(slice(n // 2, n))))
