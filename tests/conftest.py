"""Session fixtures shared by several test modules, and the order the tests run in."""

from __future__ import annotations

import pytest
from hypothesis import settings

# No per-example deadline: a test's speed is a benchmark's business, and on a busy shared machine
# an example that takes 260 ms once and 100 ms on its replay is not a failure of the code
# (hypothesis then reports it as flaky). Each test's own `@settings` still sets its examples.
settings.register_profile("flexflip", deadline=None)
settings.load_profile("flexflip")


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


def pytest_collection_modifyitems(config, items):
    """With workers (`-n 3`), the slow tests first: handed out last, the longest of them would
    leave one worker running alone at the end. Stable, so each group keeps its own order."""
    if getattr(config.option, "numprocesses", None):
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)
