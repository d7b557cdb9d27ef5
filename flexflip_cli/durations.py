"""Durations as every command prints them: one format for rig time, ETA and elapsed time."""

from __future__ import annotations

import math


def hms(seconds: float | None, unknown: str = "-") -> str:
    """Seconds as `H:MM:SS`, with days in front when over 24 h (`15d 10:36:41`), rounded to the
    second; `unknown` when the duration is not known (None, NaN, infinite)."""
    if seconds is None or not math.isfinite(seconds):
        return unknown
    seconds = max(0, int(round(seconds)))
    d, rem = divmod(seconds, 86400)
    h, rem = divmod(rem, 3600)
    m, s = divmod(rem, 60)
    return (f"{d}d " if d else "") + f"{h:d}:{m:02d}:{s:02d}"
