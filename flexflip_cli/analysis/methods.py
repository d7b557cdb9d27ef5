"""Choose a fitting method by name, run the model checks, and format the result."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import pandas as pd

from flexflip_cli.analysis.band import BandFit, band_fit
from flexflip_cli.analysis.checks import VARIANT_TERMS, BandChecks, check_band, disagreement, shape_checks_given
from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.analysis.law import LawFit, count_configs
from flexflip_cli.analysis.threshold import threshold_fit, validate_rule
from flexflip_cli.analysis.threads import one_blas_thread
from flexflip_cli.errors import InputError
from flexflip_cli.model.fit import Context, ModelFit, model_fit

METHODS: tuple[str, ...] = ("threshold", "band", "both")
MAX_N_BOOT = 10_000  # each replicate holds a rate per configuration: 10k × 1820 × 8 B ≈ 150 MB


def validate_fit_options(threshold: float, x_fraction: float, n_boot: int) -> None:
    """Refuse options no fit can use: NaN or out-of-range rule, negative or absurd n_boot."""
    validate_rule(threshold, x_fraction)
    if not 0 <= n_boot <= MAX_N_BOOT:
        raise InputError(f"--n-boot must be between 0 and {MAX_N_BOOT}, got {n_boot}")


@dataclass(frozen=True)
class FitReport:
    """What `flexflip fit` reports: the method's law(s), the band's checks, the warnings."""

    method: str
    threshold: LawFit | None
    band: BandFit | None
    checks: BandChecks | None
    warnings: tuple[str, ...]
    source: str = ""
    errors: dict[str, str] = field(default_factory=dict)
    # The band model's answer (its posterior; the design's model): the band method's law.
    # `band` is its maximum-likelihood fit, kept for the model checks and the threshold method's bootstrap.
    model: ModelFit | None = None
    notes: tuple[str, ...] = ()

    @property
    def band_law(self) -> LawFit | None:
        """The band method's law: the band model's posterior (or, without one, its ML fit)."""
        if self.model is not None:
            return self.model.law
        return self.band.law if self.band is not None else None

    @property
    def law(self) -> LawFit:
        """The law of the chosen method (the threshold one for `both`)."""
        if self.method == "band":
            law = self.band_law
            assert law is not None
            return law
        assert self.threshold is not None
        return self.threshold

    def _band_json(self) -> dict[str, object] | None:
        if self.model is not None:
            return self.model.to_json()
        return self.band.to_json() if self.band is not None else None

    def checks_json(self) -> dict[str, object]:
        return {
            "band_model": self.checks.to_json() if self.checks is not None else None,
            "band_describes_data": (self.checks.misfit() is None) if self.checks else None,
            "warnings": list(self.warnings),
            "notes": list(self.notes),
            "errors": dict(self.errors),
            # What the band model says of every x, beside whichever method's interval was asked for.
            "band_model_x": None if self.model is None else {
                "x_interval_mm": self.model.law.to_json()["x_interval_mm"], **self.model.x_json()},
        }

    def to_json(self) -> dict[str, object]:
        if self.method == "both":
            out: dict[str, object] = {
                "method": "both",
                "threshold": self.threshold.to_json() if self.threshold else None,
                "band": self._band_json(),
            }
        elif self.method == "band":
            out = self._band_json() or {}
        else:
            out = self.law.to_json()
        out["checks"] = self.checks_json()
        out["source"] = self.source
        return out


@one_blas_thread
def fit_report(df: pd.DataFrame, method: str = "threshold", threshold: float = DEFAULT_THRESHOLD,
               x_fraction: float = DEFAULT_X_FRACTION, *, n_boot: int = 1000, seed: int = 0,
               source: str = "", checks: bool = True, context: Context | None = None) -> FitReport:
    """Fit by `method`; the band model is fitted in every case for the checks and intervals.

    `context` (model/fit.py) is what the run says beyond its trials: the grid the band model's x
    interval counts over, the x rule, and the random stream of the design's decision."""
    if method not in METHODS:
        raise InputError(f"unknown fit method {method!r}; choose one of {', '.join(METHODS)}")
    validate_fit_options(threshold, x_fraction, n_boot)
    configs = count_configs(df)
    n, k = int(configs.n.sum()), int(configs.k.sum())
    if k in (0, n):
        raise InputError(f"all {n} counted trials are {'failures' if k == 0 else 'successes'}: "
                         "there is no band edge to fit a law to")
    errors: dict[str, str] = {}
    band: BandFit | None = None
    try:
        # The threshold method reports no band interval of its own: of the band's profiles it
        # needs the slope's and θ̂(mid-z)'s (the agreement check), not the intercept's or floor's.
        band = band_fit(configs, threshold, x_fraction, n_draws=n_boot, seed=seed,
                        slope_and_mid_only=method == "threshold")
    except InputError as exc:
        if method == "band":
            raise
        errors["band"] = str(exc)
    model: ModelFit | None = None
    try:
        model = model_fit(configs, threshold, x_fraction, context)
    except InputError as exc:
        if method == "band":
            raise
        errors.setdefault("band", str(exc))
    thr: LawFit | None = None
    if method != "band":
        variant = None
        if model is not None and model.particles.frame.variant != "plain" and n_boot > 0:
            variant = (model.particles.frame.variant, model.draws_at(configs, n_boot, seed))
        try:
            thr = threshold_fit(configs, threshold, x_fraction, n_boot=n_boot, seed=seed,
                                band=band if band is not None else errors.get("band"), variant=variant)
        except InputError as exc:
            if method == "threshold" or band is None:
                raise
            errors["threshold"] = str(exc)
    band_checks = check_band(band, seed) if (band is not None and checks) else None
    warnings: list[str] = []
    if band is not None and not band.converged:
        warnings.append("band model: the optimiser did not converge; do not trust its numbers")
    notes: list[str] = []
    if band_checks is not None:
        explained = VARIANT_TERMS.get(model.particles.frame.variant) if model is not None else None
        if explained:
            # The other shape terms tested on the variant the band model chose, not on the plain band.
            given = {c.term: c for c in shape_checks_given(band, explained)}
            shown = replace(band_checks, shape=tuple(given.get(c.term, c) for c in band_checks.shape))
            warnings += shown.warnings(explained=(explained,))
        else:
            warnings += band_checks.warnings()
        if explained:
            notes.append(f"the plain band is rejected ({explained}); the band model's "
                         f"{model.particles.frame.variant} variant describes it and is the one fitted (--shape)")
    if band is not None and not band.floor_identified and n_boot > 0:
        warnings.append(f"band model: chance-success floor {band.floor_note}")
    if thr is not None and model is not None:
        partial = _partial_design_notes(thr, model)
        warnings += disagreement(thr, model.law, x_interval=not partial)
        notes += partial
    elif thr is not None and band is not None:
        warnings += disagreement(thr, band.law)
    if model is not None:
        if context is not None and context.design_note:
            notes.append(context.design_note)
        notes += _verdict_notes(model)
    return FitReport(method, thr, band, band_checks, tuple(warnings), source, errors, model, tuple(notes))


def _partial_design_notes(thr: LawFit, model: ModelFit) -> list[str]:
    """One line where the threshold method must differ from the band model: it counts the tested
    cells only, and the run tested fewer than the grid holds."""
    cells = len(model.cand)
    if thr.n_configs >= cells:
        return []
    ours, theirs = _x_text(thr.x_interval_mm), _x_text(model.law.x_interval_mm)
    return [f"the threshold method counts the {thr.n_configs} tested of the grid's {cells} cells "
            f"(x {ours}); the band model counts all {cells} (x {theirs}): "
            f"{'the same interval' if ours == theirs else 'use --method band for the grid'}"]


def _verdict_notes(model: ModelFit) -> list[str]:
    """The x the band model cannot call in or out: at the cut, or undecided."""
    parts = [f"{x:g} mm {v} (P(in) {p:.2f})" for x, v, p in model.summary.x_verdicts if v in ("at the cut", "undecided")]
    return [f"band model x: {'; '.join(parts)}"] if parts else []


def _wrap(head: str, text: str, width: int = 80) -> list[str]:
    """`text` after `head`, wrapped to `width` columns, the later lines indented under it."""
    import textwrap

    return textwrap.wrap(text, width, initial_indent=head, subsequent_indent=" " * len(head),
                         break_on_hyphens=False) or [head.rstrip()]


def _pack(head: str, parts: list[str], width: int = 80) -> list[str]:
    """`parts` two spaces apart after `head`, as many to a line as fit in `width` columns."""
    lines, line = [], head
    for part in parts:
        if line.strip() and len(line) + 2 + len(part) > width and line != head:
            lines.append(line)
            line = " " * len(head) + part
        else:
            line = line + ("  " if line != head else "") + part
    return lines + [line]


def _x_text(pair: tuple[float, float]) -> str:
    return f"{pair[0]:g}–{pair[1]:g} mm" if all(math.isfinite(v) for v in pair) else "none"


def fit_law(df: pd.DataFrame, method: str = "threshold", threshold: float = DEFAULT_THRESHOLD,
            x_fraction: float = DEFAULT_X_FRACTION, *, n_boot: int = 1000,
            seed: int = 0) -> LawFit:
    """The z–θ law and x interval by `method` ('threshold' or 'band'), without the checks."""
    if method == "band":
        return model_fit(count_configs(df), threshold, x_fraction, Context(seed=seed)).law
    if method == "threshold":
        return threshold_fit(df, threshold, x_fraction, n_boot=n_boot, seed=seed)
    raise InputError(f"unknown fit method {method!r}; choose one of threshold, band")


def _ci(pair: tuple[float, float], fmt: str) -> str:
    if not all(math.isfinite(v) for v in pair):
        return "null"
    return f"[{pair[0]:{fmt}}, {pair[1]:{fmt}}]"


def format_fit(fit: LawFit) -> str:
    """A readable summary: the law with its intervals, the x interval, feasible count per x."""
    lines = [
        f"method   {fit.method}: trials {fit.n_trials}, configurations {fit.n_configs}, "
        f"feasible {fit.n_feasible} (rate ≥ {fit.threshold:g})",
        f"law      θ̂ = {fit.slope_deg_per_mm:+.3f} z {fit.intercept_deg:+.2f}   (deg, mm; R² {fit.r2:.3f}, "
        f"residual sd {fit.residual_sd_deg:.2f}°)",
        f"95 %     slope {_ci(fit.slope_ci95, '+.3f')}   intercept {_ci(fit.intercept_ci95, '.2f')}",
        f"         θ̂({fit.z_mid_mm:g}) = {fit.theta_mid_deg:.2f}° {_ci(fit.theta_mid_ci95, '.2f')}",
    ]
    if fit.ci_note:
        lines += _wrap("         intervals: ", fit.ci_note)
    elif fit.ci_method:
        lines += _wrap("         intervals: ", fit.ci_method)
    x_lo, x_hi = fit.x_interval_mm
    inside = (lambda x: x_lo <= x <= x_hi) if x_lo == x_lo else (lambda x: False)
    if x_lo == x_lo:
        lines.append(f"x        {x_lo:g} ≤ x ≤ {x_hi:g} mm   (feasible count ≥ {fit.x_fraction:g} × the best)")
    else:
        lines.append("x        no interval (no feasible configuration)")
    low_freq, high_freq = (dict(f) for f in fit.x_end_frequency)
    show_freq = bool(low_freq)
    lines += ["", "   x (mm)  feasible (z, θ)" + (" " * 24 + "chosen as low / high end"
                                                     if show_freq else "")]
    best = max((c for _, c in fit.feasible_per_x), default=0) or 1
    for x, c in fit.feasible_per_x:
        row = f"   {x:6g}  {c:4d}  {'█' * round(30 * c / best):<30} {'◀' if inside(x) else ' '}"
        if show_freq:
            row += f"  {low_freq.get(x, 0.0):5.0%} / {high_freq.get(x, 0.0):5.0%}"
        lines.append(row)
    return "\n".join(lines)


def format_model(model: ModelFit) -> str:
    """The band model's posterior: floor, shape and, per grid x, peak, width and the x's verdict."""
    m = model.model_json()
    lo, hi = m["floor_ci95"]
    frame, tests = model.particles.frame, model.particles.variant_test or {}
    lines = _wrap("band     ", f"{frame.variant} band, {frame.x_shape} x-shape; floor {100 * m['floor']:.2f} % "
                  f"[{100 * lo:.2f}, {100 * hi:.2f}] %; shape {m['shape']:.2f} (2 = Gaussian, larger = flatter top)")
    if tests:
        lines += _wrap("         ", "against the plain band (LR p): "
                       + "  ".join(f"{v} {p:.2g}" for v, (_, p) in tests.items()))
    if model.summary.variant is not None:
        _, name, value, (vlo, vhi) = model.summary.variant
        lines.append(f"         {name.replace('_', ' ')} {value:.4g} [{vlo:.4g}, {vhi:.4g}]"
                     + ("; the law is the least-squares line through the curved centre over the tested z"
                        if frame.variant == "curved" else "; θ̂ is the midpoint of the band's half-peak edges"))
    lines.append(f"         verdicts: x rule {model.context.x_rule}, tolerance {model.context.x_tolerance:g} of the cut")
    lines.append("   x (mm)  peak   width (deg)  verdict")
    verdicts = {x: v for x, v, _ in model.summary.x_verdicts}
    for x, peak, width, p_in in model.per_x():
        lines.append(f"   {x:6g}  {peak:5.3f}  {width:6.2f}       {verdicts.get(x, '?'):<10} P(in) {p_in:.2f}")
    return "\n".join(lines)


def format_band_model(band: BandFit) -> str:
    m = band.model
    if not band.floor_identified:
        floor = band.floor_note
    elif math.isfinite(band.floor_ci95[0]):
        lo, hi = band.floor_ci95
        floor = f"{100 * m.floor:.2f} % [{100 * lo:.2f}, {100 * hi:.2f}] % ({band.floor_note})"
    else:
        floor = f"{100 * m.floor:.2f} % ({band.floor_note})"
    lines = [f"band     floor {floor}; shape {m.shape:.2f} (2 = Gaussian, larger = flatter top)",
             "   x (mm)  peak   width (deg)"]
    grid = band.configs.grid_x_mm
    for x, peak, width in zip(grid, m.peak(grid), m.width_deg(grid)):
        lines.append(f"   {x:6g}  {peak:5.3f}  {width:6.2f}")
    return "\n".join(lines)


def format_checks(report: FitReport) -> str:
    lines = []
    if report.checks is not None:
        c = report.checks
        lines += _pack("checks   calibration per x  ", [f"{k.x_mm:g}: p={k.p_value:.2f}" for k in c.calibration])
        lines.append("         shape (LR p)       " + "  ".join(
            f"{s.term} {s.p_value:.2g}" for s in c.shape))
    for name, message in report.errors.items():
        lines.append(f"         {name} method could not fit: {message}")
    for n in report.notes:
        lines += _wrap("note     ", n)
    for w in report.warnings:
        lines += _wrap("warning  ", w)
    if not report.warnings:
        lines.append("         no warnings")
    return "\n".join(lines)


def format_report(report: FitReport) -> str:
    """The readable `flexflip fit` output for any method."""
    parts = [f"source   {report.source}"] if report.source else []
    if report.method == "both":
        for law in (report.threshold, report.band_law):
            if law is not None:
                parts += [format_fit(law), ""]
        if report.threshold is not None and report.band_law is not None:
            parts += [_side_by_side(report.threshold, report.band_law), ""]
    else:
        parts += [format_fit(report.law), ""]
    if report.method in ("band", "both"):
        if report.model is not None:
            parts += [format_model(report.model), ""]
        elif report.band is not None:
            parts += [format_band_model(report.band), ""]
    parts.append(format_checks(report))
    return "\n".join(parts)


def _side_by_side(thr: LawFit, band: LawFit) -> str:
    rows = [("", "threshold", "band"),
            ("slope (deg/mm)", f"{thr.slope_deg_per_mm:+.3f} {_ci(thr.slope_ci95, '+.3f')}",
             f"{band.slope_deg_per_mm:+.3f} {_ci(band.slope_ci95, '+.3f')}"),
            ("intercept (deg)", f"{thr.intercept_deg:.2f} {_ci(thr.intercept_ci95, '.2f')}",
             f"{band.intercept_deg:.2f} {_ci(band.intercept_ci95, '.2f')}"),
            (f"θ̂({thr.z_mid_mm:g}) (deg)", f"{thr.theta_mid_deg:.2f} {_ci(thr.theta_mid_ci95, '.2f')}",
             f"{band.theta_mid_deg:.2f} {_ci(band.theta_mid_ci95, '.2f')}"),
            ("x interval (mm)", _x_text(thr.x_interval_mm), _x_text(band.x_interval_mm))]
    return "\n".join(f"   {a:<18} {b:<30} {c}" for a, b, c in rows)
