"""Where a run's outcomes came from, so a synthetic result is never read as a measurement."""

from __future__ import annotations

from typing import Any

SOURCES: tuple[str, ...] = ("mock surrogate", "mechanics dry run", "rig")


def outcome_source(devices: dict[str, str], outcome_model: str) -> str:
    """`rig` when a real judge decides; otherwise the mock outcome model that does."""
    if devices.get("judge") != "mock":
        return "rig"
    return "mechanics dry run" if outcome_model == "mechanics" else "mock surrogate"


def source_of_manifest(manifest: dict[str, Any]) -> str:
    """The manifest's recorded source; inferred from its profile for runs made before it was."""
    if not manifest:
        return "unknown (a CSV: no manifest says where its outcomes came from)"
    recorded = manifest.get("outcome_source")
    if isinstance(recorded, str) and recorded:
        return recorded
    profile = manifest.get("profile")
    if not isinstance(profile, dict):
        return "unknown (the manifest holds no profile)"
    devices = profile.get("devices") if isinstance(profile.get("devices"), dict) else {}
    if manifest.get("dry_run"):
        devices = {**devices, "judge": "mock"}
    return outcome_source(devices, str(profile.get("outcome_model", "surrogate")))


def source_of_trials(path, df=None) -> str:
    """Source of a run directory (its manifest) or a CSV (its `outcome_source` column, if any)."""
    from pathlib import Path

    from flexflip_cli.analysis.journal import read_manifest

    if not isinstance(path, (str, Path)):  # a shared run: its manifest lives in the store
        return source_of_manifest(read_manifest(path))
    path = Path(path)
    if path.is_dir():
        return source_of_manifest(read_manifest(path))
    if df is not None and "outcome_source" in df.columns:
        values = sorted({str(v) for v in df["outcome_source"].dropna().unique()})
        if values:
            return " + ".join(values)
    return source_of_manifest({})
