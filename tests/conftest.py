"""Shared fixtures: real databases (a SQLite file and a PostgreSQL server this session starts),
and a place for screenshots and other artifacts that people look at."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.storage import db
from server.storage.tempserver import TempPostgres

ARTIFACTS = Path(__file__).parent / "artifacts"


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def pg_server() -> Iterator[TempPostgres]:
    """A real PostgreSQL server on 127.0.0.1 for the whole test session."""
    server = TempPostgres().start()
    yield server
    server.stop()


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    """A fresh, migrated SQLite file."""
    url = f"sqlite:///{tmp_path / 'psnlab.sqlite'}"
    db.upgrade(url)
    return url


@pytest.fixture
def pg_url(pg_server: TempPostgres) -> str:
    """A fresh, migrated PostgreSQL database."""
    url = pg_server.create_database(f"t_{uuid.uuid4().hex[:12]}")
    db.upgrade(url)
    return url


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest) -> str:
    """Each storage test runs on both engines."""
    name = "sqlite_url" if request.param == "sqlite" else "pg_url"
    return request.getfixturevalue(name)


@pytest.fixture
def configured_db(db_url: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """Point the app's settings at db_url for code that reads the configured database."""
    from server.config import get_settings

    monkeypatch.setenv("DATABASE_URL", db_url)
    get_settings.cache_clear()
    yield db_url
    get_settings.cache_clear()
