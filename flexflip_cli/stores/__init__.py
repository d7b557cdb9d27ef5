"""The run stores: one interface (`protocol.RunJournal`), two implementations — a run directory's
SQLite journal (`sqlite.py`) and a shared PostgreSQL store for several rigs (`postgres.py`).

Where a run lives is a run directory (a `Path`) or a shared run (`postgres.SharedRun`, a URL and a
name); `create_store` and `open_store` are the one place that tells the two apart, so the sweep,
the worker and the planner only ever see a `RunJournal`. The implementations are imported when
a store is opened (PostgreSQL's driver only for a shared run).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flexflip_cli.grid import PlannedTrial
    from flexflip_cli.stores.protocol import RunJournal
    from flexflip_cli.stores.sqlite import RigIdentity

DEFAULT_LEASE_S = 30.0


def is_shared(where: Any) -> bool:
    """Whether `where` names a run in a shared store (else a run directory). A SharedRun exists only
    once its module is imported, so a run directory's reader never imports it (nor what it imports:
    `status` of a run directory starts without numpy or pandas)."""
    postgres = sys.modules.get("flexflip_cli.stores.postgres")
    return postgres is not None and isinstance(where, postgres.SharedRun)


def create_store(where: Path | Any, manifest: dict[str, Any], plan: list[PlannedTrial], *, sync: str = "full",
                 rig: RigIdentity | None = None, lease_s: float = DEFAULT_LEASE_S) -> RunJournal:
    """Create the run (manifest and plan in one commit; refused if it exists) and open it.

    A shared run is opened as one worker of it, registered under `rig` (default: the manifest's
    profile on this host) with a lease of `lease_s`."""
    if is_shared(where):
        from flexflip_cli.stores.postgres import create_shared_run

        create_shared_run(where, manifest, plan)
        return open_store(where, rig=rig, lease_s=lease_s)
    from flexflip_cli.stores.sqlite import RunStore

    return RunStore.create(Path(where), manifest, plan, sync=sync)


def open_store(where: Path | Any, *, sync: str = "full", rig: RigIdentity | None = None,
               lease_s: float = DEFAULT_LEASE_S) -> RunJournal:
    """Open an existing run for writing: a run directory under its lock, or a shared run as a
    registered worker (with its heartbeat)."""
    if is_shared(where):
        from flexflip_cli.stores.postgres import SharedRunStore, read_shared_manifest
        from flexflip_cli.stores.sqlite import RigIdentity

        rig = rig or RigIdentity.of(read_shared_manifest(where).get("profile") or {})
        store = SharedRunStore(where, rig, lease_s)
        try:
            store.register()
        except BaseException:
            store.close()
            raise
        return store
    from flexflip_cli.stores.sqlite import RunStore

    return RunStore.open(Path(where), sync=sync)
