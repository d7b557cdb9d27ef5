"""A run as a publishable data set: a Frictionless Data Package (datapackage.json) with its tables.

Layout of DIR: datapackage.json, README.md, manifest.json (the run's, unchanged), data/trials.csv
and .parquet, data/attempts.csv and .parquet, figures/ (Fig. 5 and the rate figures, PNG and SVG).
The package descriptor gives each table a Table Schema: field types, units (a `unit` property and
the description), the outcome and failure-mode enumerations, and `trial_index` as the trials'
primary key. The package is built in a hidden sibling directory and renamed into place, so DIR
either appears whole or not at all.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

from flexflip_cli.errors import StoreError
from flexflip_cli.files import atomic_directory

TRIAL_OUTCOMES: tuple[str, ...] = ("success", "failure", "fault", "excluded")
ATTEMPT_OUTCOMES: tuple[str, ...] = ("fault", "aborted")

# (name, type, unit or None, description); integer columns are written without a decimal point.
TRIAL_FIELDS: tuple[tuple[str, str, str | None, str], ...] = (
    ("trial_index", "integer", None, "position of the trial in the planned run order (0-based)"),
    ("config_index", "integer", None, "index of the (x, z, θ) configuration in the grid"),
    ("repeat", "integer", None, "repeat number of this configuration (0-based)"),
    ("x_mm", "number", "mm", "hand reference point along the strip, from its tip (strip frame S)"),
    ("z_mm", "number", "mm", "hand reference point above the table (strip frame S)"),
    ("theta_deg", "number", "deg", "wrist rotation about the strip frame's Y axis; positive raises finger #2"),
    ("outcome", "string", None, "success or failure count in rates; fault: a hardware or localization "
                                "problem (says nothing about the configuration); excluded: by the operator"),
    ("failure_mode", "string", None, "why a failure failed (empty unless outcome is failure)"),
    ("success", "integer", None, "1 success, 0 failure, empty for other outcomes"),
    ("reason", "string", None, "free text from the judge or the runner"),
    ("started_at", "string", None, "UTC start time, ISO 8601"),
    ("duration_s", "number", "s", "rig time of the trial"),
    ("wall_s", "number", "s", "wall-clock time of the trial (a mock rig runs on a virtual clock)"),
    ("attempt", "integer", None, "attempt that gave this row (earlier ones are in attempts)"),
    ("tcp_x_mm", "number", "mm", "measured TCP position, robot base frame"),
    ("tcp_y_mm", "number", "mm", "measured TCP position, robot base frame"),
    ("tcp_z_mm", "number", "mm", "measured TCP position, robot base frame"),
    ("p1_readback_mpa", "number", "MPa", "finger #1 regulator readback"),
    ("p2_readback_mpa", "number", "MPa", "finger #2 regulator readback"),
    ("phase_s", "string", "s", "JSON object: seconds per phase (move, localize, fix, flex, judge, reset)"),
    ("evidence", "string", None, "JSON object: what the success judge measured"),
    ("rig_profile", "string", None, "name of the hardware profile the trial ran with"),
    ("rig_profile_hash", "string", None, "digest of that profile as loaded"),
    ("rig_host", "string", None, "host that drove the rig"),
    ("outcome_source", "string", None, "where the outcome came from: rig (a real success judge decided), "
                                       "mock surrogate or mechanics dry run (simulated, not measured)"),
    ("recorded_outcome", "string", None, "a trial excluded after the fact (flexflip exclude): the outcome it "
                                         "was recorded with; empty for the others"),
    ("exclusion_reason", "string", None, "why the trial was excluded after the fact; empty for the others"),
)
ATTEMPT_FIELDS: tuple[tuple[str, str, str | None, str], ...] = (
    ("id", "integer", None, "attempt row number"),
    ("trial_index", "integer", None, "the trial this attempt belongs to (trials.trial_index)"),
    ("attempt", "integer", None, "attempt number of that trial (1-based)"),
    ("outcome", "string", None, "fault (retried) or aborted (interrupted)"),
    ("reason", "string", None, "what went wrong"),
    ("started_at", "string", None, "UTC start time, ISO 8601"),
    ("duration_s", "number", "s", "rig time spent on the attempt"),
)


def _schema(fields: tuple[tuple[str, str, str | None, str], ...], columns: list[str],
            enums: dict[str, list[str]], required: set[str], key: str | None) -> dict[str, Any]:
    out = []
    for name, ftype, unit, text in fields:
        if name not in columns:
            continue
        field: dict[str, Any] = {"name": name, "type": ftype,
                                 "description": text + (f" ({unit})" if unit else "")}
        if unit:
            field["unit"] = unit
        constraints: dict[str, Any] = {}
        if name in enums:
            constraints["enum"] = enums[name]
        if name in required:
            constraints["required"] = True
        if name == "success":
            constraints["enum"] = [0, 1]
        if constraints:
            field["constraints"] = constraints
        out.append(field)
    # Columns a newer journal may add keep their place, typed as text.
    known = {f[0] for f in fields}
    out += [{"name": c, "type": "string"} for c in columns if c not in known]
    order = {c: i for i, c in enumerate(columns)}
    out.sort(key=lambda f: order[f["name"]])
    schema: dict[str, Any] = {"fields": out, "missingValues": [""]}
    if key:
        schema["primaryKey"] = [key]
    return schema


def _integers(df, fields: tuple[tuple[str, str, str | None, str], ...]):
    """Integer columns as nullable integers, so CSV holds 1, not 1.0."""
    df = df.copy()
    for name, ftype, _, _ in fields:
        if ftype == "integer" and name in df.columns:
            df[name] = df[name].astype("Int64")
    return df


def _slug(text: str) -> str:
    slug = re.sub(r"[^a-z0-9._-]+", "-", text.lower()).strip("-")
    return slug or "flexflip-run"


def write_package(run_dir: Path, out_dir: Path) -> list[Path]:
    """Write the run at run_dir as a data package in out_dir (which must not exist); the files written."""
    from flexflip_cli.backends.judges import FAILURE_MODES
    from flexflip_cli.stores.sqlite import read_attempts, read_manifest, read_trials_with_source

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if out_dir.exists() or out_dir.is_symlink():
        raise StoreError(f"{out_dir} already exists; not overwriting it")
    parent = out_dir.resolve().parent
    if not parent.is_dir():
        raise StoreError(f"{out_dir}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise StoreError(f"{out_dir}: {parent} is not writable")
    manifest = read_manifest(run_dir)
    trials, attempts = read_trials_with_source(run_dir), read_attempts(run_dir)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise StoreError("the package's Parquet files need pyarrow (pip install pyarrow)") from None

    with atomic_directory(out_dir, fresh=True) as tmp:  # whole, or nothing (a full disk: exit 4)
        _build(tmp, run_dir, manifest, trials, attempts, FAILURE_MODES)
    return sorted(p for p in out_dir.rglob("*") if p.is_file())


def _build(tmp: Path, run_dir: Path, manifest: dict[str, Any], trials, attempts, failure_modes) -> None:
    (tmp / "data").mkdir()
    modes = list(failure_modes) + sorted(set(trials["failure_mode"].dropna()) - set(failure_modes))
    outcomes = list(TRIAL_OUTCOMES) + sorted(set(trials["outcome"].dropna()) - set(TRIAL_OUTCOMES))
    a_outcomes = list(ATTEMPT_OUTCOMES) + sorted(set(attempts["outcome"].dropna()) - set(ATTEMPT_OUTCOMES))
    tables = (
        ("trials", _integers(trials, TRIAL_FIELDS),
         _schema(TRIAL_FIELDS, list(trials.columns), {"outcome": outcomes, "failure_mode": modes},
                 {"trial_index", "config_index", "repeat", "x_mm", "z_mm", "theta_deg", "outcome"}, "trial_index"),
         "One row per trial: its final outcome (faults and aborted attempts before it are in attempts)."),
        ("attempts", _integers(attempts, ATTEMPT_FIELDS),
         _schema(ATTEMPT_FIELDS, list(attempts.columns), {"outcome": a_outcomes},
                 {"id", "trial_index", "attempt", "outcome"}, "id"),
         "Every attempt that did not give a trial's final row: faults (retried) and aborted attempts."),
    )
    resources: list[dict[str, Any]] = []
    for name, df, schema, text in tables:
        df.to_csv(tmp / "data" / f"{name}.csv", index=False)
        df.to_parquet(tmp / "data" / f"{name}.parquet", index=False)
        resources.append({"name": name, "type": "table", "path": f"data/{name}.csv", "format": "csv",
                          "mediatype": "text/csv", "encoding": "utf-8", "description": text, "schema": schema})
        resources.append({"name": f"{name}-parquet", "type": "file", "path": f"data/{name}.parquet",
                          "format": "parquet", "mediatype": "application/vnd.apache.parquet",
                          "description": f"The {name} table as Parquet (same columns and types as {name})."})
    shutil.copyfile(run_dir / "manifest.json", tmp / "manifest.json")
    resources.append({"name": "manifest", "type": "file", "path": "manifest.json", "format": "json",
                      "mediatype": "application/json",
                      "description": "The run's manifest: grid, order, seed, the profile as loaded, versions, host."})
    figures, note = _figures(tmp, trials)
    for path in figures:
        rel = path.relative_to(tmp).as_posix()
        resources.append({"name": _slug(rel.replace("/", "-")), "type": "file", "path": rel, "format": path.suffix[1:],
                          "mediatype": "image/png" if path.suffix == ".png" else "image/svg+xml"})
    resources.append({"name": "readme", "type": "file", "path": "README.md", "format": "md",
                      "mediatype": "text/markdown", "description": "What the data set is and how to read it."})
    title = f"flexflip run {run_dir.name}"
    descriptor = {
        "name": _slug(run_dir.name), "title": title,
        "description": "Flex-and-flip grasping trials of a paper strip (Jiang, Nazir, Abbasnejad, Seo), "
                       "recorded by flexflip: one row per trial with the hand configuration and outcome. "
                       f"Outcomes: {_outcomes_text(manifest)}.",
        "created": manifest.get("started_at") or manifest.get("created_at") or "",
        "keywords": ["robotics", "manipulation", "deformable linear objects", "flex-and-flip"],
        "resources": resources,
    }
    descriptor = {k: v for k, v in descriptor.items() if v != ""}
    (tmp / "datapackage.json").write_text(json.dumps(descriptor, indent=2) + "\n")
    (tmp / "README.md").write_text(_readme(title, run_dir, manifest, trials, attempts, tables, note))


def _figures(tmp: Path, trials) -> tuple[list[Path], str]:
    """Fig. 5 and the rate figures of the paper's threshold fit, if the run supports a fit."""
    from flexflip_cli.analysis.figures import write_figures
    from flexflip_cli.analysis.threshold import threshold_fit
    from flexflip_cli.analysis.load import counted_trials
    from flexflip_cli.errors import FlexflipError, StorageError

    counted = counted_trials(trials)
    if counted.empty:
        return [], "No figures: the run has no success or failure trials yet."
    try:
        fit = threshold_fit(counted, n_boot=0)
        return write_figures(counted, fit, tmp / "figures"), "figures/: Fig. 5 and the rate figures of the threshold fit."
    except StorageError:
        raise  # a full disk is not a fit that is undefined: the package fails whole
    except (FlexflipError, ValueError) as err:
        shutil.rmtree(tmp / "figures", ignore_errors=True)
        return [], f"No figures: the threshold fit is not defined for this run ({err})."


def _outcomes_text(manifest: dict[str, Any]) -> str:
    """Where the outcomes came from, in words that keep a simulated data set from reading as measured."""
    from flexflip_cli.analysis.provenance import source_of_manifest

    source = source_of_manifest(manifest)
    if source == "rig":
        return "rig, measured (a real success judge decided each trial)"
    if source in ("mock surrogate", "mechanics dry run"):
        return f"{source}, simulated by flexflip's mock rig: not a measurement"
    return source


def _devices_text(manifest: dict[str, Any]) -> str:
    """Each device kind and its backend as the run used it (every one a mock with --dry-run)."""
    profile = manifest.get("profile") if isinstance(manifest.get("profile"), dict) else {}
    devices = profile.get("devices") if isinstance(profile.get("devices"), dict) else {}
    dry = bool(manifest.get("dry_run"))
    text = ", ".join(f"{kind} {'mock' if dry else backend}" for kind, backend in devices.items()) or "not recorded"
    return text + ("; --dry-run (every device a mock)" if dry else "")


def _readme(title: str, run_dir: Path, manifest: dict[str, Any], trials, attempts, tables, note: str) -> str:
    counts = trials["outcome"].value_counts().to_dict()
    lines = [f"# {title}", "",
             "Trials of flex-and-flip grasping of a paper strip with a soft two-fingered hand on a robot arm,",
             "recorded by flexflip. The hand configuration (x, z, θ) is given in the strip frame: origin at the",
             "strip's tip on the table, X into the strip, Z up; θ rotates the wrist, positive raising finger #2.", "",
             "## Run", "",
             f"- source run directory: `{run_dir.name}`",
             f"- outcomes: {_outcomes_text(manifest)} (column `outcome_source`)",
             f"- devices: {_devices_text(manifest)}",
             f"- seed: {manifest.get('seed')}; order: {manifest.get('order')}",
             f"- trials: {len(trials)} ({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))}); "
             f"other attempts: {len(attempts)}", "",
             "## Files", "",
             "- `datapackage.json`: Frictionless Data Package descriptor, a Table Schema per table",
             "- `data/trials.csv`, `data/trials.parquet`: one row per trial (primary key `trial_index`)",
             "- `data/attempts.csv`, `data/attempts.parquet`: faults and aborted attempts before a trial's final row",
             "- `manifest.json`: the run's manifest (grid, order, seed, hardware profile as loaded, versions)",
             f"- {note}", "",
             "Success rates count only `success` and `failure` rows; `fault` rows say nothing about the",
             "configuration. Choose a licence before depositing and add it to `datapackage.json` (`licenses`).", ""]
    for name, _, schema, text in tables:
        lines += [f"## Columns of `{name}`", "", text, "", "| column | type | meaning |", "|---|---|---|"]
        for f in schema["fields"]:
            allowed = f.get("constraints", {}).get("enum")
            extra = f"; one of {', '.join(map(str, allowed))}" if allowed else ""
            lines.append(f"| `{f['name']}` | {f['type']} | {f.get('description', '')}{extra} |")
        lines.append("")
    return "\n".join(lines)
