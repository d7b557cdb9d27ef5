"""Session fixtures shared by several test modules."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def pg_server():
    """A throwaway PostgreSQL server on a free loopback port (tests/pgserver.py), for the session."""
    pytest.importorskip("psycopg", reason="the shared-run tests need psycopg (pip install -e '.[test]')")
    from tests.pgserver import find_pg_bin, start_server, stop_server

    if find_pg_bin() is None:
        pytest.skip("PostgreSQL's initdb/pg_ctl are not installed (apt-get install postgresql-15)")
    server = start_server()
    try:
        yield server
    finally:
        stop_server(server)
