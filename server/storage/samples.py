"""The batched sample writer: one row per simulation tick, written off the tick thread.

The tick thread only appends a row (`sample_row.SampleRow`, a NamedTuple) to a list (no I/O, no
logging). A writer thread swaps the list out every `flush_interval` seconds and writes it in one
transaction, on a DB-API connection of its own (`dbapi.connect`: a participant's worker never
imports SQLAlchemy): SQLite `executemany` in WAL mode, PostgreSQL binary COPY. Rows that cannot be
written (the database is away) are held and retried; `overflowed` tells the trial runner when
more are held than the bound allows, so it can interrupt the trial cleanly instead of losing data
silently. The primary key (trial_id, tick) makes a retried batch harmless: duplicates are
ignored, never written twice."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from server.storage import dbapi
from server.storage.sample_row import PG_COPY_TYPES, SAMPLE_COLUMNS, SampleRow

if TYPE_CHECKING:
    from sqlalchemy import Engine

log = logging.getLogger(__name__)

# What the writers take: SampleRows, or plain tuples in SAMPLE_COLUMNS order (bulk writers
# such as analysis/synth.py build those from column arrays).
Row = SampleRow | tuple

_COLS = ", ".join(SAMPLE_COLUMNS)
_SQLITE_INSERT = (
    f"INSERT OR IGNORE INTO samples ({_COLS}) VALUES ({', '.join('?' * len(SAMPLE_COLUMNS))})"
)
_PG_INSERT = (
    f"INSERT INTO samples ({_COLS}) VALUES ({', '.join(['%s'] * len(SAMPLE_COLUMNS))}) "
    "ON CONFLICT DO NOTHING"
)
_UNIQUE_VIOLATION = "23505"  # PostgreSQL's SQLSTATE of a duplicate key


def write_batch(conn: Any, backend: str, rows: Sequence[Row]) -> int:
    """Write rows in one transaction on a DB-API connection (sqlite3 or psycopg) by the fastest
    path of its backend: SQLite executemany, PostgreSQL binary COPY."""
    if not rows:
        return 0
    if backend == "postgresql":
        try:
            with conn.cursor() as cur:
                with cur.copy(f"COPY samples ({_COLS}) FROM STDIN (FORMAT BINARY)") as copy:
                    copy.set_types(PG_COPY_TYPES)
                    for row in rows:
                        copy.write_row(row)
            conn.commit()
        except Exception as exc:  # a retried batch already (partly) written
            conn.rollback()
            if getattr(exc, "sqlstate", None) != _UNIQUE_VIOLATION:
                raise
            with conn.cursor() as cur:
                cur.executemany(_PG_INSERT, rows)
            conn.commit()
    else:
        cur = conn.cursor()
        try:
            cur.executemany(_SQLITE_INSERT, rows)
            conn.commit()
        except BaseException:
            conn.rollback()
            raise
        finally:
            cur.close()
    return len(rows)


def write_rows(engine: Engine, rows: Sequence[Row]) -> int:
    """`write_batch` on a connection of a SQLAlchemy engine's pool (bulk writers, tools)."""
    if not rows:
        return 0
    raw = engine.raw_connection()
    try:
        conn = raw.driver_connection
        assert conn is not None  # None only once the connection is invalidated or closed
        n = write_batch(conn, engine.dialect.name, rows)
    except BaseException:
        try:
            raw.invalidate()
        finally:
            raise
    else:
        raw.close()
    return n


@dataclass
class WriterStats:
    written: int = 0
    held: int = 0
    batches: int = 0
    failures: int = 0
    last_error: str | None = None
    overflowed: bool = False


class SampleWriter:
    """Buffers rows from the tick thread and writes them in batches from its own thread."""

    def __init__(self, url: str, flush_interval: float = 0.5, max_held: int = 18_000):
        self.url = url
        self._backend = dbapi.backend(url)
        self._conn: Any = None  # opened on the first write, reopened after a failed one
        self.flush_interval = flush_interval
        self.max_held = max_held
        self._pending: list[SampleRow] = []
        self._held: list[SampleRow] = []  # taken from _pending, not yet written
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self.stats = WriterStats()
        self._thread = threading.Thread(target=self._run, name="sample-writer", daemon=True)
        self._thread.start()

    # -- tick thread ---------------------------------------------------------------------------
    def add(self, row: SampleRow) -> None:
        with self._lock:  # uncontended: ~0.1 us; guards the swap in _write_once
            self._pending.append(row)

    @property
    def overflowed(self) -> bool:
        return self.stats.overflowed

    # -- writer thread -------------------------------------------------------------------------
    def _run(self) -> None:
        backoff = self.flush_interval
        while not self._stop:
            self._wake.wait(backoff)
            self._wake.clear()
            ok = self._write_once()
            backoff = self.flush_interval if ok else min(backoff * 2, 5.0)

    def _write_once(self) -> bool:
        with self._io_lock:
            with self._lock:
                pending, self._pending = self._pending, []
            self._held.extend(pending)
            if not self._held:
                return True
            try:
                if self._conn is None:
                    self._conn = dbapi.connect(self.url)
                n = write_batch(self._conn, self._backend, self._held)
            except Exception as exc:  # the database is away: hold and retry
                self._drop_connection()
                self.stats.failures += 1
                self.stats.last_error = str(exc).strip().splitlines()[0][:300]
                self.stats.held = len(self._held)
                self.stats.overflowed = len(self._held) > self.max_held
                if self.stats.failures == 1 or self.stats.failures % 20 == 0:
                    log.warning(
                        "sample write failed; holding %d rows: %s",
                        len(self._held),
                        self.stats.last_error,
                    )
                return False
            self.stats.written += n
            self.stats.batches += 1
            self._held = []
            self.stats.held = 0
            self.stats.overflowed = False
            return True

    def _drop_connection(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # already broken: nothing to hand back
                pass

    def flush(self, timeout: float = 10.0) -> bool:
        """Write everything added so far; True when nothing is left held."""
        deadline = time.monotonic() + timeout
        while True:
            if self._write_once():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.1)

    def close(self, timeout: float = 10.0) -> bool:
        ok = self.flush(timeout)
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._io_lock:
            self._drop_connection()
        return ok
