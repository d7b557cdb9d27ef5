"""One BLAS thread for the fitting code: its matrices have a few thousand rows at most."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")


def one_blas_thread(fn: Callable[P, R]) -> Callable[P, R]:
    """Run `fn` with OpenBLAS (or MKL) limited to one thread.

    The band model's optimiser and its products are far too small to split; with the default of
    a thread per core each BLAS call wakes threads that then spin, and on a machine busy with
    other work that doubled the time of a fit (L-BFGS-B's own small BLAS calls most of all).
    """

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper
