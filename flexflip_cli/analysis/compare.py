"""Two runs' laws side by side: the difference of slope and of θ̂ at the reference z, each with a
95 % interval and a two-sided test, and what the band model says of every x in each run.

The runs are independent samples, so the difference of an estimate has the variance of each
run's estimate added; each run's standard error is read from its own 95 % interval (half its
width over 1.96, the interval the fit reports). The test is the z-test of that difference; its
false-rejection rate is measured by simulation in tests/benchmarks/bench_compare.py.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass

import numpy as np
import pandas as pd

from flexflip_cli.errors import InputError

Z95 = 1.959963984540054
TEST = "two-sided z-test of B − A; each run's standard error from its 95 % interval"


@dataclass(frozen=True)
class Difference:
    """One quantity of the law in runs A and B, B − A with its 95 % interval, the test's p."""

    name: str
    unit: str
    a: float
    a_ci95: tuple[float, float]
    b: float
    b_ci95: tuple[float, float]

    @property
    def se(self) -> float:
        """Standard error of B − A (NaN where either run has no interval)."""
        half = [(hi - lo) / (2 * Z95) for lo, hi in (self.a_ci95, self.b_ci95)]
        return math.hypot(*half) if all(math.isfinite(h) for h in half) else math.nan

    @property
    def difference(self) -> float:
        return self.b - self.a

    @property
    def ci95(self) -> tuple[float, float]:
        return (self.difference - Z95 * self.se, self.difference + Z95 * self.se)

    @property
    def p_value(self) -> float:
        if not (math.isfinite(self.se) and self.se > 0):
            return math.nan
        return math.erfc(abs(self.difference) / self.se / math.sqrt(2))

    def to_json(self) -> dict[str, object]:
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        def pair(p: tuple[float, float]) -> list[float] | None:
            return [p[0], p[1]] if all(math.isfinite(v) for v in p) else None

        return {"unit": self.unit, "a": num(self.a), "a_ci95": pair(self.a_ci95), "b": num(self.b),
                "b_ci95": pair(self.b_ci95), "difference": num(self.difference),
                "difference_ci95": pair(self.ci95), "p_value": num(self.p_value)}


@dataclass(frozen=True)
class RunFit:
    """What the comparison needs of one run's fit (methods.FitReport)."""

    run: str
    source: str
    n_trials: int
    x_interval_mm: tuple[float, float]
    verdicts: tuple[tuple[float, str, float], ...]   # (x, verdict, P(in)) of the band model

    def to_json(self) -> dict[str, object]:
        lo, hi = self.x_interval_mm
        return {"run": self.run, "source": self.source, "n_trials": self.n_trials,
                "x_interval_mm": [lo, hi] if math.isfinite(lo) else None,
                "x_verdicts": [{"x_mm": x, "verdict": v, "p_in": p} for x, v, p in self.verdicts]}


@dataclass(frozen=True)
class Comparison:
    """`flexflip compare`: run A and run B, the method, and the differences of the law."""

    a: RunFit
    b: RunFit
    method: str
    z_ref_mm: float
    slope: Difference
    theta_ref: Difference
    notes: tuple[str, ...] = ()

    def x_differ(self) -> list[float]:
        """The grid x whose band-model verdict differs between the runs."""
        va, vb = ({x: v for x, v, _ in r.verdicts} for r in (self.a, self.b))
        return [x for x in va if x in vb and va[x] != vb[x]]

    def to_json(self) -> dict[str, object]:
        return {"a": self.a.to_json(), "b": self.b.to_json(), "method": self.method, "z_ref_mm": self.z_ref_mm,
                "slope": self.slope.to_json(), "theta_ref": self.theta_ref.to_json(), "test": TEST,
                "x_verdicts_differ_mm": self.x_differ(), "notes": list(self.notes)}

    def format(self) -> str:
        """The readable comparison, every line within 80 columns."""
        lines = [f"A        {self.a.run} ({self.a.source}, {self.a.n_trials} trials)",
                 f"B        {self.b.run} ({self.b.source}, {self.b.n_trials} trials)",
                 f"method   {self.method}; B − A with 95 % intervals, two-sided z-test"]
        for head, d, fmt in (("slope", self.slope, "+.3f"), (f"θ̂({self.z_ref_mm:g})", self.theta_ref, ".2f")):
            lines.append(f"{_pad(head, 9)}A {d.a:{fmt}} {_ci(d.a_ci95, fmt)}   B {d.b:{fmt}} {_ci(d.b_ci95, fmt)}"
                         f"   {d.unit}")
            p = d.p_value
            verdict = "" if not math.isfinite(p) else ("   differs at 5 %" if p < 0.05 else "   no difference at 5 %")
            lines.append(f"         B − A {d.difference:+.3f} {_ci(d.ci95, '+.3f')}   p {_p(p)}{verdict}")
        lines.append(f"x        A {_x(self.a.x_interval_mm)}   B {_x(self.b.x_interval_mm)}   "
                     f"({self.method} method)")
        differ = set(self.x_differ())
        va = {x: (v, p) for x, v, p in self.a.verdicts}
        vb = {x: (v, p) for x, v, p in self.b.verdicts}
        if va or vb:
            lines.append("   x (mm)  band model: A               B")
            for x in sorted(set(va) | set(vb)):
                cells = [f"{v} (P {p:.2f})" if v else "–" for v, p in (va.get(x, ("", 0.0)), vb.get(x, ("", 0.0)))]
                lines.append(f"   {x:6g}              {cells[0]:<17} {cells[1]:<17}{' ≠' if x in differ else ''}".rstrip())
        for note in self.notes:
            lines.append(f"note     {note}")
        return "\n".join(lines)


def _pad(text: str, width: int) -> str:
    """`text` padded to `width` terminal columns (a combining hat takes none)."""
    shown = sum(0 if unicodedata.combining(c) else 1 for c in text)
    return text + " " * max(1, width - shown)


def _ci(pair: tuple[float, float], fmt: str) -> str:
    return f"[{pair[0]:{fmt}}, {pair[1]:{fmt}}]" if all(math.isfinite(v) for v in pair) else "[no interval]"


def _p(p: float) -> str:
    return "–" if not math.isfinite(p) else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def _x(pair: tuple[float, float]) -> str:
    return f"{pair[0]:g}–{pair[1]:g} mm" if all(math.isfinite(v) for v in pair) else "none"


def design_of(manifest: dict, df: pd.DataFrame) -> tuple[tuple[float, ...], ...]:
    """The grid's x, z and θ values a run was planned on (its manifest's grid; a CSV's tested values)."""
    grid = manifest.get("grid") if isinstance(manifest, dict) else None
    if isinstance(grid, dict):
        from flexflip_cli.grid import GridSpec

        spec = GridSpec.from_mapping(grid)
        return tuple(tuple(float(v) for v in axis.values()) for axis in (spec.x, spec.z, spec.theta))
    return tuple(tuple(float(v) for v in np.unique(df[c].dropna())) for c in ("x_mm", "z_mm", "theta_deg"))


def check_designs(name_a: str, design_a: tuple, name_b: str, design_b: tuple) -> None:
    """InputError (one line) unless the two runs were planned on the same x, z and θ values."""
    for axis, unit, va, vb in zip(("x", "z", "θ"), ("mm", "mm", "deg"), design_a, design_b):
        if va != vb:
            raise InputError(f"{name_b} has another {axis} grid than {name_a} ({_axis(vb, unit)} vs "
                             f"{_axis(va, unit)}): runs are compared on one design")


def _axis(values: tuple[float, ...], unit: str) -> str:
    if not values:
        return "none"
    return f"{values[0]:g}–{values[-1]:g} {unit}, {len(values)} values"


def run_fit(run: str, report) -> RunFit:
    """The comparison's view of one run's FitReport."""
    law = report.law
    verdicts = tuple(report.model.summary.x_verdicts) if report.model is not None else ()
    return RunFit(run, report.source, int(law.n_trials), tuple(law.x_interval_mm), verdicts)


def compare_reports(run_a: str, report_a, run_b: str, report_b, notes: tuple[str, ...] = ()) -> Comparison:
    """The differences of slope and θ̂(z_ref) between two runs' fits of one method."""
    la, lb = report_a.law, report_b.law
    if la.z_mid_mm != lb.z_mid_mm:
        raise InputError(f"{run_b} is fitted over another z range than {run_a} "
                         f"(θ̂ at {lb.z_mid_mm:g} vs {la.z_mid_mm:g} mm): runs are compared on one design")
    slope = Difference("slope", "deg/mm", la.slope_deg_per_mm, tuple(la.slope_ci95),
                       lb.slope_deg_per_mm, tuple(lb.slope_ci95))
    theta = Difference("theta_ref", "deg", la.theta_mid_deg, tuple(la.theta_mid_ci95),
                       lb.theta_mid_deg, tuple(lb.theta_mid_ci95))
    return Comparison(run_fit(run_a, report_a), run_fit(run_b, report_b), report_a.method, float(la.z_mid_mm),
                      slope, theta, notes)
