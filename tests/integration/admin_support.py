"""Shared set-up of the admin API tests: a migrated database with one account per role, a
study with participants, and the app in-process (its lifespan running) with a client per role."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
from fastapi.testclient import TestClient

from server.api import auth
from server.config import get_settings
from server.security import hash_password
from server.storage import db, repo
from server.study.protocol import parse_protocol

PASSWORD = "correct horse battery"
PROTOCOL_YAML = """# The admin tests' own protocol: two conditions, two short trials.
name: Admin test
task: racing
conditions: [none, psn]
show_assistance: true
texts:
  consent: Test consent.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 6, countdown_s: 1, reconnect_grace_s: 20}
questionnaire:
  - {id: confidence, type: likert, prompt: "I feel confident.", scale: 5}
"""
ROLES = {"ada": "admin", "eve": "experimenter", "ana": "analyst", "eli": "experimenter"}


@functools.cache
def password_hash() -> str:
    return hash_password(PASSWORD)  # argon2 is slow on purpose: hash once for all accounts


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

    def post(self, user: str, path: str, json: object = None, **kw: object):
        c = self.client(user)
        return c.post(path, json=json, headers={"X-CSRF-Token": self.csrf[user]}, **kw)


def make_env(url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    auth.limiter.reset()
    with db.session_scope(url) as s:
        for user, role in ROLES.items():
            repo.create_experimenter(s, user, password_hash(), role)
            repo.log_event(s, f"experimenter:{user}", "account.password_changed")
        st = repo.create_study(s, parse_protocol(PROTOCOL_YAML, "admin.yaml"), PROTOCOL_YAML)
        parts = [(p.id, p.code) for p in repo.create_participants(s, st, 3)]
        sid = st.id
    from server.app import create_app

    app = create_app(with_view=False)
    with TestClient(app) as anon:
        yield AdminEnv(url, app, anon, sid, parts)
    auth.limiter.reset()
    get_settings.cache_clear()
