"""One self-contained HTML page describing a run: plan, outcomes, the law, figures, timing."""

from __future__ import annotations

import base64
import html
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from flexflip_cli.analysis.defaults import DEFAULT_THRESHOLD, DEFAULT_X_FRACTION
from flexflip_cli.analysis.figures import write_figures
from flexflip_cli.analysis.law import LawFit, recommended_configs
from flexflip_cli.analysis.load import counted_trials, load_trials, read_manifest
from flexflip_cli.analysis.methods import FitReport, fit_report
from flexflip_cli.analysis.provenance import source_of_manifest
from flexflip_cli.analysis.status import format_duration, read_status
from flexflip_cli.errors import InputError
from flexflip_cli.files import atomic_directory, atomic_outputs

PHASES: tuple[str, ...] = ("move", "localize", "fix", "flex", "judge", "reset")

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:70em;color:#222;padding:0 1em}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.2em .6em}
th{background:#f3f3f3;text-align:left}td.n{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto;display:block;margin:1em 0}pre{background:#f7f7f7;padding:.5em}
.note{color:#555;font-size:.9em}.warn{color:#8a4b00;font-weight:600}
.source{background:#fff4d6;border:1px solid #e0c060;padding:.4em .8em}
"""


@dataclass(frozen=True)
class _Fits:
    threshold: LawFit | None
    band: LawFit | None
    threshold_error: str
    band_error: str
    report: FitReport | None = None


def _fit_both(df: pd.DataFrame, threshold: float, x_fraction: float, n_boot: int,
              seed: int, source: str, context=None) -> _Fits:
    """Both fits with the checks; a method that cannot fit this run is reported, not raised."""
    try:
        rep = fit_report(df, "both", threshold, x_fraction, n_boot=n_boot, seed=seed,
                         source=source, context=context)
    except InputError as exc:
        return _Fits(None, None, str(exc), str(exc))
    return _Fits(rep.threshold, rep.band_law,
                 rep.errors.get("threshold", ""), rep.errors.get("band", ""), rep)


def _e(value: object) -> str:
    return html.escape(str(value))


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(
            f'<td class="n">{_e(c)}</td>' if isinstance(c, (int, float, np.number))
            else f"<td>{_e(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(value: float, digits: int = 3) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "–"


def _ci(pair: tuple[float, float], digits: int = 3) -> str:
    return f"[{_fmt(pair[0], digits)}, {_fmt(pair[1], digits)}]"


def _manifest_section(manifest: dict[str, object]) -> str:
    if not manifest:
        return "<p>No manifest.json in this run.</p>"
    keys = ("label", "created_at", "flexflip_version", "host", "command", "seed", "order",
            "n_trials", "dry_run", "format")
    rows = [(k, json.dumps(manifest[k]) if not isinstance(manifest[k], str) else manifest[k])
            for k in keys if k in manifest]
    grid = manifest.get("grid")
    plan = ""
    if isinstance(grid, dict):
        axes = [(name, *(grid.get(name) or ["–"] * 3)) for name in ("x", "z", "theta")]
        unit = {"x": "mm", "z": "mm", "theta": "deg"}
        plan = "<h3>Plan</h3>" + _table(
            ("axis", "start", "stop", "step"),
            [(f"{a[0]} ({unit[a[0]]})", *a[1:4]) for a in axes])
        plan += f"<p>repeats per configuration: {_e(grid.get('repeats', '–'))}</p>"
    profile = manifest.get("profile")
    profile_html = ""
    if profile is not None:
        profile_html = ("<details><summary>Profile as loaded</summary><pre>"
                        f"{_e(json.dumps(profile, indent=2, sort_keys=True))}</pre></details>")
    return _table(("key", "value"), rows) + plan + profile_html


def _counts_section(df: pd.DataFrame) -> str:
    outcomes = df["outcome"].fillna("(none)").value_counts()
    out = _table(("outcome", "trials"), [(k, int(v)) for k, v in outcomes.items()])
    if "failure_mode" in df.columns:
        failed = df[df["outcome"] == "failure"]
        modes = failed["failure_mode"].replace("", np.nan).fillna("(unspecified)").value_counts()
        if len(modes):
            out += _table(("failure mode", "failures"), [(k, int(v)) for k, v in modes.items()])
    if "recorded_outcome" in df.columns and df["recorded_outcome"].notna().any():
        gone = df[df["recorded_outcome"].notna()]
        out += (f"<p>{len(gone)} trial(s) excluded after the fact (<code>flexflip exclude</code>), left out of"
                " every rate and fit:</p>"
                + _table(("trial", "x (mm)", "z (mm)", "θ (deg)", "recorded outcome", "reason"),
                         [(int(r.trial_index), r.x_mm, r.z_mm, r.theta_deg, r.recorded_outcome, r.exclusion_reason)
                          for r in gone.itertuples()]))
    return out


def _law_section(fits: _Fits) -> str:
    rows = []
    for name, fit, err in (("threshold (paper)", fits.threshold, fits.threshold_error),
                           ("band (model posterior)", fits.band, fits.band_error)):
        if fit is None:
            rows.append((name, f"not fitted: {err}", "", "", "", "", "", ""))
            continue
        (llo, lhi), (hlo, hhi) = fit.x_interval_ci95_mm
        rows.append((name, f"θ̂ = {_fmt(fit.slope_deg_per_mm)} z + {_fmt(fit.intercept_deg, 2)}",
                     _ci(fit.slope_ci95), _ci(fit.intercept_ci95, 2),
                     f"{_fmt(fit.theta_mid_deg, 2)} {_ci(fit.theta_mid_ci95, 2)}", _fmt(fit.r2),
                     f"{fit.x_interval_mm[0]:g} ≤ x ≤ {fit.x_interval_mm[1]:g} mm",
                     f"low {_ci((llo, lhi), 0)}, high {_ci((hlo, hhi), 0)}"))
    ref = fits.threshold or fits.band
    lead = ""
    if ref is not None:
        lead = (f"<p>{ref.n_trials} counted trials over {ref.n_configs} configurations; feasible"
                f" = success rate ≥ {ref.threshold:g}; the x interval keeps x values whose "
                f"feasible count is ≥ {ref.x_fraction:g} × the best.</p>")
    z_mid = f"{ref.z_mid_mm:g}" if ref is not None else "mid-z"
    notes = "".join(f'<p class="note">{_e(f.method)} intervals: {_e(f.ci_note or f.ci_method)}</p>'
                    for f in (fits.threshold, fits.band) if f is not None)
    return lead + _table(("method", "law (deg, mm)", "slope 95 % CI", "intercept 95 % CI",
                          f"θ̂({z_mid}) 95 % CI", "R²", "x interval",
                          "x interval ends 95 % CI (mm)"), rows) + notes + _checks_html(fits)


def _checks_html(fits: _Fits) -> str:
    rep = fits.report
    if rep is None:
        return ""
    out = ""
    if rep.model is not None:
        m = rep.model.model_json()
        lo, hi = m["floor_ci95"]
        verdicts = {x: v for x, v, _ in rep.model.summary.x_verdicts}
        out += (f"<h3>Band model</h3><p>{_e(rep.model.particles.frame.x_shape)} x-shape; chance-success floor "
                f"{m['floor']:.3f} [{lo:.3f}, {hi:.3f}]; shape {m['shape']:.2f} (2 = Gaussian); x rule "
                f"{_e(rep.model.context.x_rule)}, verdicts at P ≥ {rep.model.context.p_target:g} with a tolerance of "
                f"{rep.model.context.x_tolerance:g} around the cut</p>"
                + _table(("x (mm)", "peak", "width (deg)", "verdict", "P(in)"),
                         [(x, round(pk, 3), round(wd, 2), verdicts.get(x, ""), round(p_in, 3))
                          for x, pk, wd, p_in in rep.model.per_x()]))
    elif rep.band is not None:
        b = rep.band
        floor = (f"{b.model.floor:.3f} {_ci(b.floor_ci95)}" if b.floor_identified
                 else b.floor_note)
        grid = b.configs.grid_x_mm
        out += (f"<h3>Band model</h3><p>chance-success floor {_e(floor)}; shape "
                f"{b.model.shape:.2f} (2 = Gaussian)</p>"
                + _table(("x (mm)", "peak", "width (deg)"),
                         [(float(x), round(float(p), 3), round(float(w), 2)) for x, p, w in
                          zip(grid, b.model.peak(grid), b.model.width_deg(grid))]))
    if rep.checks is not None:
        out += "<h3>Model checks</h3>" + _table(
            ("check", "statistic", "p-value"),
            [(f"calibration at x = {c.x_mm:g} mm", round(c.statistic, 2), round(c.p_value, 4))
             for c in rep.checks.calibration]
            + [(f"shape: {s.term}", round(s.lr_statistic, 2), float(f"{s.p_value:.3g}"))
               for s in rep.checks.shape])
    out += "".join(f'<p class="note">note: {_e(n)}</p>' for n in rep.notes)
    if rep.warnings:
        out += "".join(f'<p class="warn">warning: {_e(w)}</p>' for w in rep.warnings)
    else:
        out += '<p class="note">No warnings: the band model describes the data and the methods agree.</p>'
    return out


def _recommend_section(df: pd.DataFrame, fits: _Fits) -> str:
    fit = fits.threshold or fits.band
    if fit is None:
        return "<p>No law could be fitted, so nothing is recommended.</p>"
    z_grid = np.unique(counted_trials(df)["z_mm"])
    rec = recommended_configs(fit, z_grid)
    if rec.empty:
        return "<p>No recommended configurations.</p>"
    rows = []
    for r in rec.itertuples(index=False):
        band_theta = (round(float(fits.band.theta_hat_deg(r.z_mm)), 2)
                      if fits.band is not None else "–")
        rows.append((float(r.x_mm), float(r.z_mm), float(r.theta_deg), band_theta,
                     "yes" if r.theta_in_tested_range else "no (extrapolated)"))
    return (f"<p>x in the {fit.method} interval, θ = θ̂(z) for each tested z.</p>"
            + _table(("x (mm)", "z (mm)", f"θ̂ {fit.method} (deg)", "θ̂ band (deg)",
                      "θ inside tested range"), rows))


def _timing_section(df: pd.DataFrame, manifest: dict[str, object]) -> str:
    planned = {}
    profile = manifest.get("profile")
    if isinstance(profile, dict) and isinstance(profile.get("timing"), dict):
        planned = profile["timing"]
    measured: dict[str, list[float]] = {}
    if "phase_s" in df.columns:
        for text in df["phase_s"].dropna():
            try:
                phases = json.loads(text) if isinstance(text, str) else {}
            except json.JSONDecodeError:
                continue
            for name, seconds in (phases.items() if isinstance(phases, dict) else ()):
                if isinstance(seconds, (int, float)) and math.isfinite(seconds):
                    measured.setdefault(name, []).append(float(seconds))
    # The profile names a phase's time `<phase>_s` (timing.localize_s); the journal names it `<phase>`.
    planned = {k.removesuffix("_s"): v for k, v in planned.items() if k.endswith("_s") and k.removesuffix("_s") in PHASES}
    names = [p for p in PHASES if p in measured or p in planned]
    names += sorted(set(measured) - set(names))
    rows = []
    for name in names:
        vals = np.array(measured.get(name, []))
        rows.append((name, len(vals), _fmt(float(vals.mean()), 2) if vals.size else "–",
                     _fmt(float(np.median(vals)), 2) if vals.size else "–",
                     _fmt(float(np.percentile(vals, 95)), 2) if vals.size else "–",
                     format_duration(float(vals.sum())) if vals.size else "–",
                     planned.get(name, "–")))
    if not rows:
        return "<p>No per-phase timing recorded.</p>"
    total = ""
    if "duration_s" in df.columns and df["duration_s"].notna().any():
        d = df["duration_s"].dropna()
        total = (f"<p>Trial duration: mean {d.mean():.1f} s, total {format_duration(d.sum())}"
                 f" over {len(d)} trials.</p>")
    return total + _table(("phase", "trials", "mean (s)", "median (s)", "p95 (s)", "total",
                           "profile (s)"), rows)


def _figures_section(df: pd.DataFrame, fit: LawFit | None, fig_dir: Path) -> str:
    if fit is None:
        return "<p>No figures: no law could be fitted.</p>"
    captions = {
        "fig5_feasible_3d": "Feasible configurations (rate ≥ threshold) with the fitted law plane"
                            " (cf. the paper's Fig. 5).",
        "rate_per_x": "Success rate over (z, θ) at each x, with the law drawn.",
        "feasible_per_x": "Feasible configurations per x and the chosen x interval.",
    }
    out = []
    for path in write_figures(df, fit, fig_dir):
        if path.suffix != ".png":
            continue
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        caption = captions.get(path.stem, path.stem)
        out.append(f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{data}">'
                   f"<figcaption>{_e(caption)}</figcaption></figure>")
    return "".join(out)


def _x_cell(law: dict) -> str:
    """A decision's x interval: the x that are `in` and what is not decided, or (older decisions)
    the most likely interval."""
    if "x_verdicts" in law:
        from flexflip_cli.adaptive.text import verdicts_text

        return verdicts_text(law)
    return "–".join(f"{v:g}" for v in law["x_interval_mm"]) if law.get("x_interval_mm") else ""


def _adaptive_section(run_dir: Path, df: pd.DataFrame, fig_dir: Path) -> str:
    """Each batch's decision and the law at that point, and where the trials went."""
    from flexflip_cli.adaptive.figures import write_adaptive_figures
    from flexflip_cli.stores.sqlite import read_batches

    decisions = read_batches(run_dir)
    rows = []
    for d in decisions:
        law = d.get("law") or {}
        rows.append((d["batch"], d["n_trials_before"], d["n_chosen"], d["reason"],
                     _fmt(law.get("slope_deg_per_mm", math.nan)), _fmt(law.get("slope_half_width", math.nan)),
                     _fmt(law.get("theta_mid_deg", math.nan), 2), _fmt(law.get("theta_half_width", math.nan), 2),
                     _x_cell(law),
                     _fmt(law.get("p_interval", math.nan), 2)))
    captions = {"adaptive_trials_by_batch": "Where the trials went: tested configurations coloured by batch.",
                "adaptive_half_widths": "Posterior 95 % half-widths (slope, θ̂ at mid-z) and P(x interval)"
                                        " against trials used, with the targets."}
    figs = []
    for path in write_adaptive_figures(df, decisions, fig_dir):
        if path.suffix == ".png":
            data = base64.b64encode(path.read_bytes()).decode("ascii")
            caption = captions.get(path.stem, path.stem)
            figs.append(f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{_e(caption)}</figcaption></figure>")
    table = _table(("batch", "trials before", "chosen", "why", "slope", "±", "θ̂(mid-z)", "±", "x (mm)",
                    "P(x)"), rows)
    return table + "".join(figs)


def is_page_path(out: Path) -> bool:
    """Whether `report --out` names the page (`report.html`) rather than a directory for it."""
    return Path(out).suffix.lower() in (".html", ".htm") and not Path(out).is_dir()


def write_report(run_dir: Path | str | Sequence[Path | str], out_dir: Path | str, *,
                 threshold: float = DEFAULT_THRESHOLD, x_fraction: float = DEFAULT_X_FRACTION,
                 n_boot: int = 1000, seed: int = 0) -> Path:
    """Write out_dir/report.html (and the figures it embeds under out_dir/figures); its path.

    An out_dir named `*.html` that is not a directory is the page itself: written there, its
    figures embedded only (the page is self-contained), so one file is what appears. Several run
    directories are pooled (load.load_pooled: one grid, profile and outcome source) into one page.
    """
    from flexflip_cli.analysis.load import Pooling, load_pooled

    runs = [Path(r) for r in run_dir] if isinstance(run_dir, (list, tuple)) else [Path(run_dir)]
    out_dir = Path(out_dir)
    if is_page_path(out_dir):
        import tempfile

        if len(runs) > 1:
            load_pooled(runs)  # runs that do not pool are refused before a folder is made
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".flexflip-report.", dir=out_dir.parent) as tmp:
            made = write_report(runs, tmp, threshold=threshold, x_fraction=x_fraction, n_boot=n_boot, seed=seed)
            with atomic_outputs(out_dir) as (partial,):
                os.replace(made, partial)
        return out_dir
    pooling = None
    if len(runs) > 1:
        df = load_pooled(runs)
        pooling = Pooling.of(df)
    else:
        df = load_trials(runs[0])
    manifest = read_manifest(runs[0]) if runs[0].is_dir() else {}
    status_html = ""
    for run in runs:
        if run.is_dir():
            st = read_status(run)
            status_html += (f"<p>{_e(run.name) + ': ' if pooling else ''}Status <b>{_e(st.status)}</b>: "
                            f"{st.done}/{st.planned} trials done, "
                            f"{st.faults} faults retried, rig time {_e(format_duration(st.rig_time_s))}"
                            f", updated {_e(st.updated_at)}.</p>")
    if pooling is not None:
        status_html += (f"<p><b>Pooled</b>: {len(runs)} runs of one grid, profile and outcome source "
                        f"({' + '.join(map(str, pooling.counted_trials))} counted trials); the manifest below "
                        f"is the first run's.</p>")
    source = source_of_manifest(manifest)
    from flexflip_cli.model.fit import context_of

    fits = _fit_both(df, threshold, x_fraction, n_boot, seed, source, context_of(runs[0], seed=seed))
    with atomic_directory(out_dir) as into:  # a full disk leaves neither a page nor an empty folder
        _write_page(into, runs, df, manifest, fits, status_html, source)
    return out_dir / "report.html"


def _write_page(into: Path, runs: list[Path], df: pd.DataFrame, manifest: dict, fits, status_html: str,
                source: str) -> None:
    """report.html and its figures (under figures/), into the directory `into`."""
    run_dir = runs[0]
    title = (str(manifest.get("label") or run_dir.name) if len(runs) == 1
             else "pooled: " + " + ".join(r.name for r in runs))
    sections = [
        ("Run", status_html + _manifest_section(manifest)),
        ("Outcomes", _counts_section(df)),
        ("Law", _law_section(fits)),
        ("Recommended configurations", _recommend_section(df, fits)),
        ("Figures", _figures_section(df, fits.threshold or fits.band, into / "figures")),
        ("Timing per phase", _timing_section(df, manifest)),
    ]
    if manifest.get("adaptive") and len(runs) == 1:
        sections.insert(3, ("Adaptive design", _adaptive_section(run_dir, df, into / "figures")))
    body = "".join(f"<h2>{_e(name)}</h2>{content}" for name, content in sections)
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>flexflip report: {_e(title)}</title><style>{_CSS}</style></head>"
            f"<body><h1>flexflip report: {_e(title)}</h1>"
            f'<p class="note">{_e(" + ".join(map(str, runs)))}</p>'
            f'<p class="source">Outcomes from: <b>{_e(source)}</b></p>{body}</body></html>\n')
    (into / "report.html").write_text(page, encoding="utf-8")
