"""Shared fixtures: real databases (a SQLite file and a PostgreSQL server this session starts),
and a place for screenshots and other artifacts that people look at. Markers (`browser`,
`postgres`, `slow`) are applied here by folder and fixture, so `make test-fast` can leave them
out without every test file having to remember them."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.storage import db
from server.testing.tempserver import TempPostgres

TESTS = Path(__file__).parent
ARTIFACTS = TESTS / "artifacts"

# Fixtures that start (or use) the session's PostgreSQL server. db_url counts only for its
# "postgresql" parameter: the SQLite half stays in the fast set.
PG_FIXTURES = frozenset({"pg_server", "pg_url"})
# Files whose tests start PostgreSQL servers of their own (TempPostgres), not through a fixture.
PG_FILES = frozenset({"integration/test_db_outage.py"})

# Tests that take long (listed with their measured time in tests/slow.txt).
SLOW = frozenset(
    line.split("#", 1)[0].strip()
    for line in (TESTS / "slow.txt").read_text().splitlines()
    if line.split("#", 1)[0].strip()
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        rel = item.path.relative_to(TESTS)
        if rel.parts[0] == "browser":
            item.add_marker(pytest.mark.browser)
        fixtures = set(getattr(item, "fixturenames", ()))
        callspec = getattr(item, "callspec", None)
        pg_param = callspec is not None and callspec.params.get("db_url") == "postgresql"
        if fixtures & PG_FIXTURES or pg_param or rel.as_posix() in PG_FILES:
            item.add_marker(pytest.mark.postgres)
        name = item.name.split("[", 1)[0]
        if rel.as_posix() in SLOW or f"{rel.as_posix()}::{name}" in SLOW:
            item.add_marker(pytest.mark.slow)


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
