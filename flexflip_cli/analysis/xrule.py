"""The paper's x rule on feasible counts per grid x (numpy only: the adaptive design uses it too)."""

from __future__ import annotations

import numpy as np


def x_interval_from_counts(counts: np.ndarray, x_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Index bounds (inclusive) of the contiguous run around the best x with count ≥ fraction·best.

    `counts` is (..., n_x); the best x is the first maximum. Rows whose best count is 0 get -1.
    """
    counts = np.asarray(counts, dtype=float)
    n_x = counts.shape[-1]
    best = np.argmax(counts, axis=-1)
    best_count = np.take_along_axis(counts, best[..., None], axis=-1)
    ok = counts >= x_fraction * best_count
    j = np.arange(n_x)
    # The run ends at the first failing x on either side of the best one.
    left_bad = np.where(~ok & (j < best[..., None]), j, -1).max(axis=-1)
    right_bad = np.where(~ok & (j > best[..., None]), j, n_x).min(axis=-1)
    lo, hi = left_bad + 1, right_bad - 1
    empty = best_count[..., 0] <= 0
    return np.where(empty, -1, lo), np.where(empty, -1, hi)
