"""The paper's Table II: successes / trials and success rate per validation run, with Wilson CIs."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from flexflip_cli.analysis.intervals import wilson_interval
from flexflip_cli.analysis.load import counted_trials

HEADER = ("Type of paper", "Successes/Trials", "Success rate", "95 % CI (Wilson)")


@dataclass(frozen=True)
class TableRow:
    """One validation run: counted trials, successes, rate (0–1) and its Wilson 95 % interval."""

    label: str
    successes: int
    trials: int
    rate: float
    ci95: tuple[float, float]
    source: str = ""

    def cells(self) -> tuple[str, str, str, str]:
        """The row as the paper prints it (rates in %, one decimal)."""
        if self.trials == 0:
            return self.label, "0/0", "–", "–"
        lo, hi = self.ci95
        return (self.label, f"{self.successes}/{self.trials}", f"{100 * self.rate:.1f} %",
                f"[{100 * lo:.1f}, {100 * hi:.1f}]")

    def to_json(self) -> dict[str, object]:
        """A JSON record: label, successes, trials, rate and rate_ci95 (fractions, 0–1)."""
        return {"label": self.label, "successes": self.successes, "trials": self.trials,
                "rate": self.rate if self.trials else None,
                "rate_ci95": list(self.ci95) if self.trials else None, "source": self.source}


def table_rows(runs: Sequence[tuple]) -> list[TableRow]:
    """One row per (label, trials[, source]) run, counting success / failure trials only."""
    rows = []
    for label, df, *rest in runs:
        counted = counted_trials(df)
        n = int(len(counted))
        k = int(counted["success"].sum())
        rows.append(TableRow(label=label, successes=k, trials=n, rate=k / n if n else float("nan"),
                             ci95=wilson_interval(k, n), source=rest[0] if rest else ""))
    return rows


def format_table(rows: Sequence[TableRow]) -> str:
    """Plain-text Table II with aligned columns (label left, numbers right-aligned)."""
    lines = [HEADER] + [row.cells() for row in rows]
    widths = [max(len(line[i]) for line in lines) for i in range(len(HEADER))]
    out = []
    for i, line in enumerate(lines):
        label = line[0].ljust(widths[0])
        rest = [cell.rjust(w) if i else cell.ljust(w) for cell, w in zip(line[1:], widths[1:])]
        out.append("  ".join([label, *rest]).rstrip())
        if i == 0:
            out.append("-" * len(out[0]))
    return "\n".join(out + _source_lines(rows))


def _source_lines(rows: Sequence[TableRow]) -> list[str]:
    """Where each row's outcomes came from: one line when the runs share a source."""
    sources = sorted({row.source for row in rows if row.source})
    if len(sources) == 1:
        return [f"outcomes from: {sources[0]}"]
    return [f"outcomes of {row.label}: {row.source}" for row in rows if row.source]


def n_configurations(df: pd.DataFrame) -> int:
    """Distinct (x, z, θ) configurations among the counted trials (1 for a validation run)."""
    return int(len(counted_trials(df)[["x_mm", "z_mm", "theta_deg"]].drop_duplicates()))


def table_records(rows: Sequence[TableRow]) -> list[dict[str, object]]:
    """The table as JSON records."""
    return [row.to_json() for row in rows]


# The paper's Table II: (type of paper, successes, trials) by grammage (gsm).
PAPER_TABLE_II: dict[int, tuple[str, int, int]] = {
    70: ("Writing Paper (70 gsm)", 51, 65), 80: ("Printing paper (80 gsm)", 56, 65),
    100: ("Laid Paper (100 gsm)", 58, 65), 140: ("Texture Paper (140 gsm)", 62, 65),
    160: ("Kraft Paper (160 gsm)", 59, 65), 200: ("Color Cardboard (200 gsm)", 61, 65),
}
PAPER_HEADER = ("Paper's Table II", "Paper 95 % CI (Wilson)")
PAPER_SOURCE = "Jiang et al., Table II"


_GSM_IN_LABEL = re.compile(r"(\d+(?:\.\d+)?)\s*gsm\b", re.IGNORECASE)


def label_gsm(label: str) -> float | None:
    """The grammage a label names ("Writing paper (70 gsm)": 70); None if it names none or several."""
    found = {float(m) for m in _GSM_IN_LABEL.findall(label)}
    return found.pop() if len(found) == 1 else None


@dataclass(frozen=True)
class PaperMatch:
    """Which row of the paper's Table II a run is set beside, the grammage that chose it and why."""

    gsm: float | None
    by: str | None  # "label", "strip.gsm" or "label and strip.gsm"; None when no grammage decided
    row: TableRow | None
    note: str

    def to_json(self) -> dict[str, object]:
        return {"gsm": self.gsm, "by": self.by, "row": None if self.row is None else self.row.label,
                "note": self.note}


def match_paper(label: str, profile_gsm: float | None) -> PaperMatch:
    """The paper's row for a run: by the grammage its label names and its profile's strip.gsm.

    When the two disagree no row is matched: which paper was on the rig is not known, so neither
    is guessed (the profile's strip.gsm may be left at its default while the label names the paper).
    """
    named = label_gsm(label)
    if named is not None and profile_gsm is not None and named != profile_gsm:
        return PaperMatch(None, None, None, f"none (label {named:g} gsm ≠ profile's strip.gsm {profile_gsm:g})")
    gsm = named if named is not None else profile_gsm
    by = ("label and strip.gsm" if named is not None and profile_gsm is not None
          else "label" if named is not None else "strip.gsm" if gsm is not None else None)
    if gsm is None:
        return PaperMatch(None, None, None, "none (no grammage in its label or profile)")
    row = paper_row(gsm)
    if row is None:
        return PaperMatch(gsm, by, None, f"none (Table II has no {gsm:g} gsm paper; by {by})")
    return PaperMatch(gsm, by, row, f"{row.label}, by {by}")


def paper_row(gsm: float | None) -> TableRow | None:
    """The paper's Table II row for this grammage (None if the paper tested no such paper)."""
    if gsm is None or int(round(gsm)) != gsm or int(gsm) not in PAPER_TABLE_II:
        return None
    label, k, n = PAPER_TABLE_II[int(gsm)]
    return TableRow(label=label, successes=k, trials=n, rate=k / n, ci95=wilson_interval(k, n),
                    source=PAPER_SOURCE)


def format_table_with_paper(rows: Sequence[TableRow], matches: Sequence[PaperMatch], width: int | None = None) -> str:
    """Table II of the runs with the paper's rate and Wilson interval for the same paper beside each
    row; below it, where the outcomes came from and which of the paper's rows each run was matched to.

    Wider than `width` columns, the paper's row is stacked under each run's instead, in the same
    columns (`  Table II`)."""
    head = HEADER + PAPER_HEADER
    lines = [head]
    for row, paper in zip(rows, (m.row for m in matches)):
        extra = ("–", "–") if paper is None else (f"{paper.successes}/{paper.trials} = {paper.cells()[2]}", paper.cells()[3])
        lines.append(row.cells() + extra)
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    if width is not None and sum(widths) + 2 * (len(widths) - 1) > width:
        lines = [HEADER]
        for row, paper in zip(rows, (m.row for m in matches)):
            lines += [row.cells(), ("  Table II", "–", "", "") if paper is None else ("  Table II", *paper.cells()[1:])]
        widths = [max(len(line[i]) for line in lines) for i in range(len(HEADER))]
    out = []
    for i, line in enumerate(lines):
        cells = [line[0].ljust(widths[0])] + [c.rjust(w) if i else c.ljust(w) for c, w in zip(line[1:], widths[1:])]
        out.append("  ".join(cells).rstrip())
        if i == 0:
            out.append("-" * len(out[0]))
    out += _source_lines(rows)
    out.append(f"paper's rows: {PAPER_SOURCE} (measured), by grammage:")
    out += [f"  {row.label}: {m.note}" for row, m in zip(rows, matches)]
    return "\n".join(out)

