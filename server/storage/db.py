"""Engines, sessions and migrations for the configured database (SQLite or PostgreSQL)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from sqlalchemy.orm import Session, sessionmaker

from server.config import ROOT, get_settings
from server.storage import dbapi

MIGRATIONS = ROOT / "migrations"


class DatabaseUnavailable(RuntimeError):
    """The database cannot be reached; the message is one clear line for people."""


class StoreUnavailable(RuntimeError):
    """The database cannot take a write now (away, read-only, full, or a held write of the
    same participant not yet written): worth retrying later."""


# PostgreSQL SQLSTATEs worth a retry: connection, transaction rollback (deadlock,
# serialization), insufficient resources (disk full), operator intervention, system error,
# read-only transaction (a standby or default_transaction_read_only)
_RETRY_SQLSTATES = ("08", "40", "53", "57", "58", "25006")


def unavailable(exc: BaseException) -> bool:
    """True when `exc` means the store is away or cannot write now (retry later), False for a
    write it will never accept (a constraint, bad data)."""
    if isinstance(
        exc,
        OperationalError
        | InterfaceError
        | PoolTimeout
        | OSError
        | DatabaseUnavailable
        | StoreUnavailable,
    ):
        return True
    if not isinstance(exc, DBAPIError):
        return False
    sqlstate = getattr(exc.orig, "sqlstate", None)
    return exc.connection_invalidated or (
        isinstance(sqlstate, str) and sqlstate.startswith(_RETRY_SQLSTATES)
    )


def reason(exc: BaseException) -> str:
    """One line for people: the driver's message without SQL or parameters."""
    orig = getattr(exc, "orig", None) or exc
    lines = str(orig).strip().splitlines()
    return (lines[0] if lines else type(exc).__name__)[:300]


def make_engine(url: str | None = None) -> Engine:
    url = url or get_settings().database_url
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": dbapi.SQLITE_TIMEOUT_S}
        )
        event.listen(engine, "connect", lambda conn, _record: dbapi.sqlite_pragmas(conn))
        return engine
    if u.drivername == "postgresql":  # the psycopg 3 driver, also for COPY
        url = u.set(drivername="postgresql+psycopg").render_as_string(hide_password=False)
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=10)


@lru_cache
def engine_for(url: str) -> Engine:
    return make_engine(url)


def get_engine() -> Engine:
    return engine_for(get_settings().database_url)


@lru_cache
def _sessionmaker(url: str) -> sessionmaker[Session]:
    return sessionmaker(bind=engine_for(url), expire_on_commit=False)


@contextmanager
def session_scope(url: str | None = None) -> Iterator[Session]:
    """A session that commits on success and rolls back on error."""
    session = _sessionmaker(url or get_settings().database_url)()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def describe(url: str) -> str:
    return make_url(url).render_as_string(hide_password=True)


def check_connection(url: str | None = None) -> None:
    """Raise DatabaseUnavailable with one readable line when the database cannot be reached."""
    url = url or get_settings().database_url
    try:
        with engine_for(url).connect() as conn:
            conn.execute(text("SELECT 1"))
    except OSError as exc:  # e.g. the SQLite file's folder cannot be made
        raise DatabaseUnavailable(f"cannot reach the database {describe(url)}: {exc}") from None
    except OperationalError as exc:
        raise DatabaseUnavailable(
            f"cannot reach the database {describe(url)}: {reason(exc)}"
        ) from None


def check_writable(url: str | None = None) -> None:
    """Raise StoreUnavailable unless the database takes a write now: a committed no-op update
    of alembic's one row (a read-only or full SQLite file, a read-only PostgreSQL fail here).
    Waits at most ~2 s for a lock."""
    url = url or get_settings().database_url
    eng = engine_for(url)
    sqlite = eng.dialect.name == "sqlite"
    try:
        with eng.connect() as conn:
            if sqlite:
                conn.exec_driver_sql("PRAGMA busy_timeout=2000")
            try:
                if not sqlite:
                    conn.exec_driver_sql("SET LOCAL lock_timeout = '2s'")
                conn.execute(text("UPDATE alembic_version SET version_num = version_num"))
                conn.commit()
            finally:
                if sqlite:  # the pooled connection gets its usual wait back
                    try:
                        conn.rollback()
                        conn.exec_driver_sql("PRAGMA busy_timeout=30000")
                    except Exception:
                        conn.invalidate()
    except Exception as exc:  # whatever fails a no-op write means the store cannot write
        raise StoreUnavailable(reason(exc)) from None


def _alembic_config(url: str):  # alembic.config.Config
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["url"] = url
    return cfg


def upgrade(url: str | None = None, revision: str = "head") -> None:
    from alembic import command

    url = url or get_settings().database_url
    check_connection(url)
    command.upgrade(_alembic_config(url), revision)


def downgrade(url: str | None = None, revision: str = "base") -> None:
    from alembic import command

    url = url or get_settings().database_url
    check_connection(url)
    command.downgrade(_alembic_config(url), revision)


def current_revision(url: str | None = None) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine_for(url or get_settings().database_url).connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()
