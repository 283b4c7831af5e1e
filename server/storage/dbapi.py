"""A DB-API connection to the configured database, opened without SQLAlchemy: what a
participant's worker writes its samples through (server/storage/samples.py), so that the
worker, and the fork server every worker starts from, never import SQLAlchemy (~19 MB of every
worker's resident memory; docs/performance.md, "Worker memory"). Everything else in the
platform reaches the database through `db.py`'s engines; both read the same URL the same way
(tests/integration/test_dbapi.py checks this against SQLAlchemy's own parsing)."""

from __future__ import annotations

import sqlite3
from typing import Any
from urllib.parse import unquote

SQLITE_TIMEOUT_S = 30.0  # many worker processes write one file: wait, never fail


def backend(url: str) -> str:
    """ "sqlite" or "postgresql": the URL's scheme without its driver (`postgresql+psycopg`)."""
    name = url.partition(":")[0].partition("+")[0]
    if name not in ("sqlite", "postgresql"):
        raise ValueError(f"unsupported database URL scheme {name!r} (sqlite or postgresql)")
    return name


def sqlite_path(url: str) -> str:
    """The database file of a `sqlite:///relative` or `sqlite:////absolute` URL, as
    SQLAlchemy reads it (":memory:" for `sqlite://`)."""
    rest = url.partition("://")[2].partition("?")[0]
    return unquote(rest[1:]) if rest.startswith("/") and len(rest) > 1 else ":memory:"


def sqlite_pragmas(conn: Any) -> None:
    """Every SQLite connection's settings (this one and each of `db.py`'s engines)."""
    cur = conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")  # readers never block the sample writer
    cur.execute("PRAGMA synchronous=NORMAL")  # durable at each checkpoint; WAL keeps it safe
    cur.execute("PRAGMA foreign_keys=ON")
    # an updated or deleted row's old bytes are zeroed where that costs no I/O, so that no
    # stale copy of a participant's data lingers in a page (a deletion turns it fully on:
    # server/study/scrub.py)
    cur.execute("PRAGMA secure_delete=FAST")
    cur.execute(f"PRAGMA busy_timeout={int(SQLITE_TIMEOUT_S * 1000)}")
    cur.close()


def connect(url: str) -> Any:
    """A new DB-API connection (sqlite3, or psycopg for PostgreSQL), not in autocommit: the
    caller commits or rolls back. The SQLite one may be used from any thread, one at a time."""
    if backend(url) == "sqlite":
        conn = sqlite3.connect(sqlite_path(url), timeout=SQLITE_TIMEOUT_S, check_same_thread=False)
        sqlite_pragmas(conn)
        conn.commit()
        return conn
    import psycopg  # only a PostgreSQL worker pays for the driver

    # libpq reads the URL itself (user, password, host, port, query) once the driver is gone
    return psycopg.connect("postgresql://" + url.partition("://")[2])
