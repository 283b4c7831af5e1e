"""The sample writer's own connection (`server.storage.dbapi`) reads a database URL as the
platform's engines do (SQLAlchemy's `make_url`), and writes where they read."""

from __future__ import annotations

import pytest
from sqlalchemy import func, make_url, select

from server.storage import db, dbapi
from server.storage.models import Sample
from server.storage.sample_row import SAMPLE_COLUMNS
from server.storage.samples import write_batch
from tests.support.trials import study_with_trial


@pytest.mark.parametrize(
    "url",
    [
        "sqlite:///data/psnlab.db",
        "sqlite:////tmp/a b/psnlab.db",
        "sqlite:////tmp/x%20y.db",
        "sqlite:///rel/dir/file.sqlite?timeout=5",
        "sqlite://",
    ],
)
def test_a_sqlite_url_names_the_file_sqlalchemy_opens(url: str) -> None:
    assert dbapi.backend(url) == "sqlite"
    assert dbapi.sqlite_path(url) == (make_url(url).database or ":memory:")


def test_backends_and_a_bad_scheme() -> None:
    assert dbapi.backend("postgresql+psycopg://u:p@127.0.0.1:5432/db") == "postgresql"
    assert dbapi.backend("postgresql://u@127.0.0.1/db") == "postgresql"
    with pytest.raises(ValueError, match="mysql"):
        dbapi.backend("mysql://u@h/db")


def test_rows_written_on_the_writers_connection_are_what_the_engine_reads(db_url: str) -> None:
    trial_id = study_with_trial(db_url)
    rows = [
        (trial_id, k, k / 60, *[float(k)] * 17, None, k % 7 == 0, None, None, None)
        for k in range(50)
    ]
    assert len(rows[0]) == len(SAMPLE_COLUMNS)
    conn = dbapi.connect(db_url)
    try:
        assert write_batch(conn, dbapi.backend(db_url), rows) == 50
        assert write_batch(conn, dbapi.backend(db_url), rows[40:]) == 10  # a retry: ignored
    finally:
        conn.close()
    with db.session_scope(db_url) as s:
        n = s.scalar(select(func.count()).select_from(Sample).where(Sample.trial_id == trial_id))
        hit = s.scalar(select(func.count()).where(Sample.trial_id == trial_id, Sample.collision))
    assert n == 50 and hit == 8
