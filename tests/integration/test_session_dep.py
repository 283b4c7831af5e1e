"""The request's session (`SessionDep`, server/api/deps.py): what a handler wrote is committed
before the answer starts to go out (read back from a second connection to the SQLite file the
moment the app sends `http.response.start`), an error rolls the whole request back, and under
`StoreRoute` a store failure, in the handler or at the commit, answers 503 and keeps nothing."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any

import pytest
from fastapi import APIRouter, Depends, FastAPI, HTTPException
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from server.api.deps import SessionDep, request_session
from server.api.participant import RETRY_AFTER_S, StoreRoute
from server.storage import repo
from tests.integration.admin_support import PASSWORD, AdminEnv, make_env

Probe = Callable[[], Any]
# FastAPI's default scope for the same dependency: finished only once the answer is out
LateSession = Annotated[Session, Depends(request_session, scope="request")]


class AtResponseStart:
    """ASGI wrapper: when the app starts its answer to `path`, run `probe` (which reads the
    database over its own connection) and keep what it saw."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.probes: dict[str, Probe] = {}
        self.seen: dict[str, Any] = {}

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        probe = self.probes.get(scope.get("path", "")) if scope["type"] == "http" else None
        if probe is None:
            await self.app(scope, receive, send)
            return

        async def watched(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                self.seen[scope["path"]] = probe()
            await send(message)

        await self.app(scope, receive, watched)


def _file(url: str) -> Path:
    return Path(url.removeprefix("sqlite:///"))


def _read(url: str, sql: str, *args: Any) -> Any:
    """One value, over a connection of its own (not the app's engine or pool)."""
    con = sqlite3.connect(_file(url), timeout=5)
    try:
        row = con.execute(sql, args).fetchone()
        return row[0] if row else None
    finally:
        con.close()


def _events(url: str, action: str) -> int:
    return _read(url, "select count(*) from events where action = ?", action)


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def test_an_admin_write_is_committed_before_the_answer_is_sent(env: AdminEnv) -> None:
    probe = AtResponseStart(env.app)
    c = TestClient(probe)
    login = c.post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
    csrf = login.json()["csrf_token"]
    path = f"/api/admin/studies/{env.study_id}/status"
    probe.probes[path] = lambda: (
        _read(env.url, "select status from studies where id = ?", env.study_id),
        _events(env.url, "study.closed"),
    )
    r = c.post(path, json={"status": "closed"}, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and r.json()["status"] == "closed"
    assert probe.seen[path] == ("closed", 1)  # the study and its audit entry, both stored


def test_a_participant_step_is_committed_before_the_answer_is_sent(env: AdminEnv) -> None:
    probe = AtResponseStart(env.app)
    c = TestClient(probe)
    pid, code = env.participants[0]
    path = f"/api/p/{code}/steps/consent"
    probe.probes[path] = lambda: _read(
        env.url, "select status || ':' || current_step from participants where id = ?", pid
    )
    r = c.post(path, json={"payload": {"agree": True}})
    assert r.status_code == 200 and r.json()["step"] == "instructions", r.text
    assert probe.seen[path] == "active:1"


# -- a small app of its own: the same dependency, routes that write and then fail ------------


def _app() -> FastAPI:
    app = FastAPI()
    plain = APIRouter()
    store = APIRouter(route_class=StoreRoute)

    def write(s: Session, action: str) -> None:
        repo.log_event(s, "test", action)
        s.flush()  # the row is in the database's transaction, not yet committed

    def routes(router: APIRouter, prefix: str) -> None:
        @router.post(f"{prefix}/ok")
        def ok(s: SessionDep) -> dict[str, bool]:
            write(s, f"{prefix}/ok")
            return {"ok": True}

        @router.post(f"{prefix}/refused")
        def refused(s: SessionDep) -> dict[str, bool]:
            write(s, f"{prefix}/refused")
            raise HTTPException(409, "refused after a write")

    routes(plain, "/plain")
    routes(store, "/api/store")

    @plain.post("/plain/late")
    def late_commit(s: LateSession) -> dict[str, bool]:
        write(s, "/plain/late")
        return {"ok": True}

    @store.post("/api/store/away")
    def away(s: SessionDep) -> dict[str, bool]:
        write(s, "/api/store/away")
        raise OperationalError("select 1", {}, Exception("the store went away"))

    @store.post("/api/store/commit-fails")
    def commit_fails(s: SessionDep) -> dict[str, bool]:
        write(s, "/api/store/commit-fails")

        def refuse(session: Session) -> None:
            raise OperationalError("commit", {}, Exception("disk I/O error"))

        event.listen(s, "before_commit", refuse)  # the commit itself fails
        return {"ok": True}

    app.include_router(plain)
    app.include_router(store)
    return app


@pytest.fixture
def small(
    sqlite_url: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[TestClient, AtResponseStart, str]]:
    from server.config import get_settings

    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    probe = AtResponseStart(_app())
    with TestClient(probe, raise_server_exceptions=False) as c:
        yield c, probe, sqlite_url
    get_settings.cache_clear()


@pytest.mark.parametrize("prefix", ["/plain", "/api/store"])
def test_the_commit_comes_before_the_answer_and_the_probe_can_tell(small, prefix: str) -> None:
    c, probe, url = small
    for path in (f"{prefix}/ok", "/plain/late"):
        probe.probes[path] = lambda path=path: _events(url, path)
    assert c.post(f"{prefix}/ok").status_code == 200
    assert probe.seen[f"{prefix}/ok"] == 1
    # FastAPI's default scope commits only once the answer is out: the probe sees nothing yet
    assert c.post("/plain/late").status_code == 200
    assert probe.seen["/plain/late"] == 0 and _events(url, "/plain/late") == 1


@pytest.mark.parametrize("prefix", ["/plain", "/api/store"])
def test_an_error_after_a_write_keeps_nothing(small, prefix: str) -> None:
    c, _, url = small
    r = c.post(f"{prefix}/refused")
    assert r.status_code == 409 and r.json() == {"detail": "refused after a write"}
    assert _events(url, f"{prefix}/refused") == 0


@pytest.mark.parametrize("what", ["away", "commit-fails"])
def test_a_store_failure_under_store_route_answers_503_and_keeps_nothing(small, what) -> None:
    c, _, url = small
    r = c.post(f"/api/store/{what}")
    assert r.status_code == 503 and r.headers["Retry-After"] == str(RETRY_AFTER_S), r.text
    assert "tries again by itself" in r.json()["detail"]
    assert _events(url, f"/api/store/{what}") == 0
