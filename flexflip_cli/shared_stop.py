"""`flexflip stop --store URL --run R`: ask every live worker of a shared run to finish its trial
and stop. The request is one worker state value, `stopping` (shared_store.STOPPING), which each
worker's heartbeat reads; a worker started afterwards registers as `running` and works on."""

from __future__ import annotations

from flexflip_cli.errors import InputError, StoreError
from flexflip_cli.shared_store import STOPPING, SharedRun, _db_errors, _has_schema, _lost, _run_row, connect


def request_stop(ref: SharedRun) -> list[str]:
    """Mark every live worker of the run `stopping`; the workers asked. InputError when none is
    working it (nothing to stop), StoreError for an unknown run."""
    conn = connect(ref.url)
    try:
        if not _has_schema(conn):
            raise StoreError(f"no run named {ref.name!r} in the store (it holds no flexflip runs)")
        with conn.transaction():
            _run_row(conn, ref.name)
            asked = conn.execute(
                f"UPDATE flexflip_workers SET status = '{STOPPING}' WHERE run = %s AND status IN ('running', 'paused')"
                " AND (lease_s IS NULL OR last_seen > now() - make_interval(secs => lease_s)) RETURNING worker",
                (ref.name,)).fetchall()
    except _db_errors() as exc:
        raise _lost(exc, ref.url) from None
    finally:
        conn.close()
    if not asked:
        raise InputError(f"no worker is working shared run {ref.name!r}: nothing to stop")
    return [w[0] for w in asked]
