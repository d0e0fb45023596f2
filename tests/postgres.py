"""A throw-away PostgreSQL server for the tests that need one, started from the server binaries
(Debian's `postgresql` package: `make test` installs it when it runs as root and finds none).

The server runs as the `postgres` user when the tests run as root (initdb refuses root), listens
only on a Unix socket in its own temporary directory with a free port number, and is stopped at
the end of the session. UAVCLUSTER_TEST_PG_URL, when set, names a server to use instead.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

from .sitl import wait_until


def server_binaries() -> Path | None:
    """The directory with initdb and pg_ctl: on PATH, or Debian's /usr/lib/postgresql/N/bin."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(found).resolve().parent
    for bindir in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if os.access(f"{bindir}/initdb", os.X_OK) and os.access(f"{bindir}/pg_ctl", os.X_OK):
            return Path(bindir)
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _as_server_user(cmd: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return cmd
    return ["runuser", "-u", "postgres", "--", *cmd]


@contextlib.contextmanager
def postgres_server() -> Iterator[str]:
    """Yield a base URL (postgresql+psycopg://postgres@/{db}?host=...&port=...) with {db} to fill in."""
    bindir = server_binaries()
    if bindir is None:
        raise FileNotFoundError("no PostgreSQL server binaries (initdb, pg_ctl)")
    root = Path(tempfile.mkdtemp(prefix="uavc-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
        shutil.chown(sock, "postgres")
    port = _free_port()
    log = root / "server.log"
    try:
        subprocess.run(_as_server_user([str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "-A", "trust",
                                        "--no-sync", "-E", "UTF8"]), check=True, capture_output=True, timeout=120)
        subprocess.run(_as_server_user([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60",
                                        "-o", f"-k {sock} -p {port} -c listen_addresses='' -c fsync=off",
                                        "start"]), check=True, capture_output=True, timeout=90)
        yield f"postgresql+psycopg://postgres@/{{db}}?host={sock}&port={port}"
    finally:
        subprocess.run(_as_server_user([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"]),
                       capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


def create_database(base_url: str) -> str:
    """A new empty database on the server; its URL."""
    import psycopg
    from sqlalchemy.engine import make_url

    name = f"uavc_{uuid.uuid4().hex[:12]}"
    admin = make_url(base_url.format(db="postgres"))
    params = {"host": admin.query["host"], "port": admin.query["port"], "user": admin.username, "dbname": "postgres"}
    wait_until(lambda: _connectable(params), 30, 0.2, "PostgreSQL accepting connections")
    with psycopg.connect(**params, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return base_url.format(db=name)


def _connectable(params: dict) -> bool:
    import psycopg

    try:
        psycopg.connect(**params, connect_timeout=2).close()
        return True
    except psycopg.OperationalError:
        return False
