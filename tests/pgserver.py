"""A throwaway PostgreSQL server for the shared-run tests: initdb + pg_ctl in a temp directory.

The server listens on a free loopback port with trust authentication for one superuser,
`flexflip`, and owns a database `flexflip`. initdb refuses to run as root, so under root (CI,
these machines) the cluster is made and run by the unprivileged `postgres` or `nobody` user.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

PG_BIN_DIRS = [Path(f"/usr/lib/postgresql/{v}/bin") for v in (15, 16, 17, 14)]


def find_pg_bin() -> Path | None:
    """The directory holding initdb and pg_ctl, or None."""
    for d in PG_BIN_DIRS:
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    found = shutil.which("initdb")
    return Path(found).resolve().parent if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_as() -> str | None:
    """The user to run the server as: None for ourselves, else an unprivileged account."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            pwd.getpwnam(name)
            return name
        except KeyError:
            continue
    raise RuntimeError("running as root and no unprivileged user (postgres, nobody) to run PostgreSQL")


@dataclass
class PgServer:
    """One running cluster: its data directory, port and the URL of its `flexflip` database."""

    bin_dir: Path
    root: Path
    port: int
    user: str | None

    @property
    def data_dir(self) -> Path:
        return self.root / "data"

    @property
    def url(self) -> str:
        return f"postgresql://flexflip@127.0.0.1:{self.port}/flexflip"

    def _cmd(self, *args: str) -> list[str]:
        cmd = [str(self.bin_dir / args[0]), *args[1:]]
        return ["runuser", "-u", self.user, "--", *cmd] if self.user else cmd

    def _pg_ctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(self._cmd("pg_ctl", "-D", str(self.data_dir), *args), capture_output=True, text=True,
                              check=check, timeout=60)

    def init(self) -> None:
        self.data_dir.mkdir()
        if self.user:
            info = pwd.getpwnam(self.user)
            os.chown(self.root, info.pw_uid, info.pw_gid)
            os.chown(self.data_dir, info.pw_uid, info.pw_gid)
            os.chmod(self.root, 0o755)
        subprocess.run(self._cmd("initdb", "-D", str(self.data_dir), "-U", "flexflip", "--auth=trust",
                                 "--no-sync", "-E", "UTF8", "--locale=C"),
                       capture_output=True, text=True, check=True, timeout=120)

    def start(self) -> None:
        opts = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off "
                "-c synchronous_commit=off -c full_page_writes=off -c max_connections=60")
        self._pg_ctl("-w", "-t", "60", "-o", opts, "-l", str(self.root / "server.log"), "start")

    def stop(self, mode: str = "fast") -> None:
        self._pg_ctl("-w", "-t", "60", "-m", mode, "stop", check=False)

    def create_database(self, name: str = "flexflip") -> None:
        import psycopg

        with psycopg.connect(f"postgresql://flexflip@127.0.0.1:{self.port}/postgres", autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        import psycopg

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                psycopg.connect(self.url, connect_timeout=2).close()
                return
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)


def start_server() -> PgServer:
    """initdb, start, create the `flexflip` database; the caller stops it (`stop_server`)."""
    bin_dir = find_pg_bin()
    if bin_dir is None:
        raise FileNotFoundError("PostgreSQL's initdb/pg_ctl not found (install the postgresql-15 package)")
    root = Path(tempfile.mkdtemp(prefix="flexflip-pg-"))
    server = PgServer(bin_dir, root, _free_port(), _run_as())
    try:
        server.init()
        for attempt in range(3):
            try:
                server.start()
                break
            except subprocess.CalledProcessError:
                # Another process (a second test worker's server) may have taken the free port
                # between our probe and the server's bind: try a new one.
                if attempt == 2:
                    raise
                server.stop("immediate")
                server.port = _free_port()
        server.create_database()
    except BaseException:
        stop_server(server)
        raise
    return server


def stop_server(server: PgServer) -> None:
    server.stop("immediate")
    shutil.rmtree(server.root, ignore_errors=True)
