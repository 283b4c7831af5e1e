"""Shared set-up of the admin API tests: a migrated database with one account per role, a
study with participants, and the app in-process (its lifespan running) with a client per role."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
from fastapi.testclient import TestClient

from server.api import auth
from server.config import get_settings
from server.security import hash_password
from server.storage import db, repo
from server.study.protocol import load_protocol

PASSWORD = "correct horse battery"
ROLES = {"ada": "admin", "eve": "experimenter", "ana": "analyst", "eli": "experimenter"}


@dataclass
class AdminEnv:
    url: str
    app: object
    anon: TestClient
    study_id: int
    participants: list[tuple[int, str]]  # (id, code)
    clients: dict[str, TestClient] = field(default_factory=dict)
    csrf: dict[str, str] = field(default_factory=dict)

    def client(self, user: str) -> TestClient:
        """A logged-in client for `user` (its own cookie jar)."""
        if user not in self.clients:
            c = TestClient(self.app)  # no lifespan of its own: shares app.state.live
            r = c.post("/api/admin/login", json={"username": user, "password": PASSWORD})
            assert r.status_code == 200, r.text
            self.clients[user], self.csrf[user] = c, r.json()["csrf_token"]
        return self.clients[user]

    def post(self, user: str, path: str, json: object = None, **kw: object):  # noqa: ANN201
        c = self.client(user)
        return c.post(path, json=json, headers={"X-CSRF-Token": self.csrf[user]}, **kw)


def make_env(url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    auth.limiter.reset()
    with db.session_scope(url) as s:
        for user, role in ROLES.items():
            repo.create_experimenter(s, user, hash_password(PASSWORD), role)
            repo.log_event(s, f"experimenter:{user}", "account.password_changed")
        model, text = load_protocol("tests/data/short_racing.yaml")
        st = repo.create_study(s, model, text)
        parts = [(p.id, p.code) for p in repo.create_participants(s, st, 3)]
        sid = st.id
    from server.app import create_app

    app = create_app(with_view=False)
    with TestClient(app) as anon:
        yield AdminEnv(url, app, anon, sid, parts)
    auth.limiter.reset()
    get_settings.cache_clear()
