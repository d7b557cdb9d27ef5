"""A sweep's progress on stderr: a bar that fits the terminal, or log lines when there is none.

At a terminal: one line that fits its width. From 40 columns up it has a bar (10–40 cells) and
as many of the fields (done/total, success so far, ETA, faults, elapsed, rig ETA) as fit, in that
order of importance; below 40 columns only the fields that fit, without a bar.

Without a terminal (nohup, systemd, `tee`): one plain line each time another 1 % of the trials
is done or 60 s have passed since the last line, and one at the end.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, TextIO

from flexflip_cli.durations import hms
from flexflip_cli.runner import SweepProgress

MIN_BAR, MAX_BAR, BAR_FROM_COLUMNS = 10, 40, 40
LINE_EVERY_FRACTION, LINE_EVERY_S = 0.01, 60.0


@dataclass
class _Rate:
    """Wall time per trial done in this process, for the ETA."""

    t0: float
    done0: int | None = None

    def eta_s(self, p: SweepProgress, now: float) -> float | None:
        if self.done0 is None:
            self.done0, self.t0 = p.done, now
            return None
        n = p.done - self.done0
        return (now - self.t0) / n * (p.total - p.done) if n > 0 else None


def success_text(p: SweepProgress) -> str:
    judged = p.successes + p.failures
    return f"{p.successes}/{judged} ({100 * p.successes / judged:.0f}%)" if judged else "-"


def progress_fields(p: SweepProgress, eta_s: float | None, elapsed_s: float) -> list[str]:
    """The fields of a progress line, most important first."""
    return [
        f"{p.done}/{p.total}",
        f"success {success_text(p)}",
        f"ETA {hms(eta_s)}",
        f"faults {p.faults}",
        f"elapsed {hms(elapsed_s)}",
        f"rig ETA {hms(p.rig_s_per_trial * (p.total - p.done))}",
    ]


def fit_line(fields: list[str], width: int, fraction: float) -> str:
    """One line of at most `width` characters: a bar if there is room for one, then the fields."""
    room = max(1, width)
    with_bar = room >= BAR_FROM_COLUMNS
    budget = room - (MIN_BAR + 1 if with_bar else 0)
    text = ""
    for f in fields:
        candidate = f"{text} {f}" if text else f
        if len(candidate) > budget:
            break
        text = candidate
    if not text:
        text = fields[0][:budget] if budget > 0 else ""
    if not with_bar:
        return text
    n = max(MIN_BAR, min(MAX_BAR, room - len(text) - 1))
    full = int(round(max(0.0, min(1.0, fraction)) * n))
    return "━" * full + "─" * (n - full) + " " + text


class ProgressLines:
    """Plain progress lines for a log: every 1 % of the trials or every 60 s, and at the end."""

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        every_fraction: float = LINE_EVERY_FRACTION,
        every_s: float = LINE_EVERY_S,
    ) -> None:
        self.stream = stream or sys.stderr
        self.clock = clock
        self.every_fraction = every_fraction
        self.every_s = every_s
        self._start = clock()
        self._rate = _Rate(self._start)
        self._last_t: float | None = None
        self._last_done = -1

    def __call__(self, p: SweepProgress) -> None:
        now = self.clock()
        eta = self._rate.eta_s(p, now)
        step = max(1, int(p.total * self.every_fraction))
        if self._last_t is not None:
            if p.done == self._last_done and p.done >= p.total:
                return  # the end was already reported
            due = p.done >= p.total or p.done - self._last_done >= step or now - self._last_t >= self.every_s
            if not due:
                return
        self._last_t, self._last_done = now, p.done
        pct = 100.0 * p.done / p.total if p.total else 100.0
        judged = p.successes + p.failures
        rate = f"{p.successes}/{judged} ({100 * p.successes / judged:.1f} %)" if judged else "-"
        rig_eta = hms(p.rig_s_per_trial * (p.total - p.done)) if p.done else "-"
        print(
            f"flexflip: progress {p.done}/{p.total} ({pct:.1f} %), success {rate}, faults {p.faults}, "
            f"ETA {hms(eta) if p.done < p.total else '0:00:00'} (rig time {rig_eta})",
            file=self.stream,
            flush=True,
        )


@contextmanager
def progress_display(enabled: bool = True) -> Iterator[Callable[[SweepProgress], None]]:
    """The bar at a terminal, log lines without one; nothing if disabled."""
    from rich.console import Console

    console = Console(stderr=True)
    if not enabled:
        yield lambda p: None
        return
    if not console.is_terminal:
        yield ProgressLines(sys.stderr)
        return
    with terminal_bar(console) as update:
        yield update


@contextmanager
def terminal_bar(console) -> Iterator[Callable[[SweepProgress], None]]:
    """A live one-line display that refits itself to the console's width at every refresh."""
    from rich.live import Live
    from rich.text import Text

    clock = time.monotonic
    rate = _Rate(clock())
    start = clock()
    state: dict[str, SweepProgress | float | None] = {"p": None, "eta": None}
    last = [0.0]

    class _Line:
        def __rich_console__(self, console, options):  # noqa: ANN001 - rich's protocol
            p = state["p"]
            if p is None:
                yield Text("")
                return
            fields = progress_fields(p, state["eta"], clock() - start)
            frac = p.done / p.total if p.total else 1.0
            # One column short of the width: a line that fills the last column wraps on some terminals.
            yield Text(fit_line(fields, options.max_width - 1, frac), no_wrap=True, overflow="crop")

    with Live(_Line(), console=console, refresh_per_second=4, transient=False) as live:

        def update(p: SweepProgress) -> None:
            now = clock()
            state["eta"] = rate.eta_s(p, now)
            state["p"] = p
            if now - last[0] >= 0.1 or p.done >= p.total:
                last[0] = now
                live.refresh()

        yield update
