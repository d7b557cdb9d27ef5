"""Reading a run's files without pandas: the journal opened read-only, the manifest, what a
source is. For the commands that only look (`status`, `--watch`), whose start-up this keeps
free of pandas; the frames are analysis/load.py's."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from flexflip_cli.errors import InputError


def connect_readonly(db_path: Path) -> sqlite3.Connection:
    """Open a journal read-only so a live writer is never blocked or modified."""
    # mode=ro keeps this process from ever taking a write lock; a short busy timeout lets a
    # reader wait out a checkpoint instead of failing, without holding anything the writer needs.
    uri = f"file:{db_path.resolve().as_posix()}?mode=ro"
    conn = sqlite3.connect(uri, uri=True, timeout=2.0, isolation_level=None)
    conn.row_factory = sqlite3.Row
    return conn


def _is_shared(source: object) -> bool:
    return hasattr(source, "read_trials") and hasattr(source, "read_manifest") and hasattr(source, "url")


def read_manifest(run_dir: Path | object) -> dict[str, object]:
    """The run's manifest.json (or a shared run's manifest) as a dict; {} for a CSV or a run without one."""
    if _is_shared(run_dir):
        return run_dir.read_manifest()  # a stores.postgres.SharedRun reads its own from the store
    path = Path(run_dir) / "manifest.json"
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(manifest, dict):
        raise InputError(f"{path} does not hold a JSON object")
    return manifest
