"""Access control of the dashboard: sessions, roles, CSRF, login rate limiting, cookies, the
one-time password, and that a participant's code opens nothing under /admin."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.config import get_settings
from tests.integration.admin_support import PASSWORD, PROTOCOL_YAML, AdminEnv, make_env

PAGES = ["/admin", "/admin/studies/1", "/admin/participants/1", "/admin/trials/1/replay",
         "/admin/audit", "/admin/accounts"]


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def admin_api_routes(app: object) -> list[tuple[str, str]]:
    """Every admin API operation in the OpenAPI schema, with its path parameters filled in."""
    fill = {"table": "samples", "token": "x" * 20}
    out = []
    for path, ops in app.openapi()["paths"].items():  # type: ignore[attr-defined]
        if not path.startswith("/api/admin") or path == "/api/admin/login":
            continue
        concrete = re.sub(r"\{(\w+)\}", lambda m: fill.get(m.group(1), "1"), path)
        out += [(method.upper(), concrete) for method in ops]
    return out


def count(env: AdminEnv, sql: str) -> int:
    with sa.create_engine(env.url).connect() as c:
        return c.execute(sa.text(sql)).scalar()


def test_every_admin_api_refuses_a_request_without_a_valid_session(env: AdminEnv) -> None:
    routes = admin_api_routes(env.app)
    assert len(routes) >= 25  # the schema lists the admin API (a guard against an empty loop)
    bogus = TestClient(env.app, cookies={"psn_admin": "not-a-session"})
    for method, path in routes:
        for client in (env.anon, bogus):
            r = client.request(method, path, json={"reason": "x", "n": 1})
            assert r.status_code == 401, (method, path, r.status_code, r.text)
    for path in PAGES:
        r = env.anon.get(path, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/admin/login"), path
    for path in ("/admin/studies", "/admin/logout", "/admin/password"):
        assert env.anon.post(path, data={"csrf_token": "x"}).status_code in (401, 422), path
    assert env.anon.get("/admin/replay-view/whatever/").status_code == 401
    from starlette.testclient import WebSocketDenialResponse

    with pytest.raises(WebSocketDenialResponse):  # the replay's viser socket, too
        with env.anon.websocket_connect("/admin/replay-view/whatever"):
            pass


def test_an_expired_session_is_refused(env: AdminEnv) -> None:
    c = env.client("eve")
    assert c.get("/api/admin/studies").status_code == 200
    with sa.create_engine(env.url).begin() as conn:
        conn.execute(sa.text("update admin_sessions set expires_at = '2000-01-01 00:00:00'"))
    assert c.get("/api/admin/studies").status_code == 401


def test_a_participant_code_reaches_no_admin_route(env: AdminEnv) -> None:
    pid, code = env.participants[0]
    assert env.anon.get(f"/api/p/{code}").status_code == 200  # the code is a valid one
    as_cookie = TestClient(env.app, cookies={"psn_admin": code})
    headers = {"Authorization": f"Bearer {code}", "X-CSRF-Token": code}
    for method, path in admin_api_routes(env.app):
        for client in (as_cookie, env.anon):
            r = client.request(method, path, headers=headers, params={"code": code},
                               json={"reason": "x", "n": 1})
            assert r.status_code == 401, (method, path, r.status_code)
    for path in PAGES + [f"/admin/participants/{pid}"]:
        r = as_cookie.get(path, headers=headers, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")


def test_an_analyst_reads_and_exports_but_cannot_intervene(env: AdminEnv) -> None:
    pid, _ = env.participants[0]
    sid = env.study_id
    ana = env.client("ana")
    for path in ("/api/admin/studies", f"/api/admin/studies/{sid}/participants",
                 f"/api/admin/participants/{pid}", "/api/admin/events",
                 f"/api/admin/studies/{sid}/export/participants.csv", f"/admin/studies/{sid}",
                 f"/admin/participants/{pid}", "/admin/audit"):
        assert ana.get(path).status_code == 200, path
    before = (count(env, "select count(*) from participants"),
              count(env, "select count(*) from events"))
    for path, body in [
        (f"/api/admin/participants/{pid}/pause", {"reason": "r"}),
        (f"/api/admin/participants/{pid}/resume", {"reason": "r"}),
        (f"/api/admin/participants/{pid}/abort", {"reason": "r"}),
        (f"/api/admin/participants/{pid}/exclude", {"reason": "r"}),
        (f"/api/admin/participants/{pid}/condition", {"reason": "r", "condition": "none"}),
        (f"/api/admin/participants/{pid}/delete", {"reason": "r", "confirm": "x"}),
        (f"/api/admin/studies/{sid}/links", {"n": 3}),
        (f"/api/admin/studies/{sid}/status", {"status": "closed"}),
        ("/api/admin/trials/1/exclude", {"reason": "r"}),
        ("/api/admin/accounts", {"username": "mallory", "role": "admin"}),
    ]:
        r = env.post("ana", path, body)
        assert r.status_code == 403, (path, r.status_code, r.text)
        assert "analyst" in r.json()["detail"]
    assert ana.get(f"/api/admin/studies/{sid}/links.csv").status_code == 403
    assert env.post("ana", "/api/admin/studies", files={
        "protocol": ("p.yaml", PROTOCOL_YAML.encode())},
        json=None).status_code == 403
    assert (count(env, "select count(*) from participants"),
            count(env, "select count(*) from events")) == before
    assert count(env, "select count(*) from participants where excluded") == 0
    # An experimenter may run studies but not manage accounts.
    assert env.client("eve").get("/api/admin/accounts").status_code == 403
    assert env.client("eve").get("/admin/accounts").status_code == 403


def test_a_request_without_the_csrf_token_changes_nothing(env: AdminEnv) -> None:
    pid, _ = env.participants[0]
    sid = env.study_id
    eve = env.client("eve")
    env.client("ana")  # another session's token is not this session's
    changes = [(f"/api/admin/participants/{pid}/exclude", {"reason": "r"}),
               (f"/api/admin/participants/{pid}/condition", {"reason": "r", "condition": "none"}),
               (f"/api/admin/studies/{sid}/links", {"n": 2}),
               (f"/api/admin/studies/{sid}/status", {"status": "closed"})]
    events = count(env, "select count(*) from events")
    for path, body in changes:
        for headers in ({}, {"X-CSRF-Token": "wrong"}, {"X-CSRF-Token": env.csrf["ana"]}):
            r = eve.post(path, json=body, headers=headers)
            assert r.status_code == 403 and "CSRF" in r.json()["detail"], (path, headers)
    # The form routes: a missing form field is refused just the same.
    r = eve.post("/admin/studies", files={"protocol": (
        "p.yaml", PROTOCOL_YAML.encode())})
    assert r.status_code == 403
    assert eve.post("/admin/logout", data={}).status_code == 403
    assert eve.get("/api/admin/me").status_code == 200  # still logged in
    assert count(env, "select count(*) from events") == events
    assert count(env, "select count(*) from participants") == 3
    assert count(env, "select count(*) from studies") == 1
    with sa.create_engine(env.url).connect() as c:
        assert c.execute(sa.text("select status from studies")).scalar() == "open"
        assert not c.execute(sa.text("select excluded from participants where id = :i"),
                             {"i": pid}).scalar()
    # With the token, the same request works.
    assert env.post("eve", f"/api/admin/studies/{sid}/status", {"status": "closed"}
                    ).status_code == 200


def test_login_is_rate_limited_per_username_and_per_client(env: AdminEnv) -> None:
    c = TestClient(env.app)
    for _ in range(5):
        assert c.post("/api/admin/login", json={"username": "eve", "password": "nope"}
                      ).status_code == 401
    r = c.post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
    assert r.status_code == 429 and int(r.headers["Retry-After"]) > 0
    assert count(env, "select count(*) from events where action = 'auth.login_failed'") == 5
    from server.api import auth

    auth.limiter.reset()
    for user in ("u1", "u2", "u3", "u4", "u5"):  # guessing many names from one client
        c.post("/api/admin/login", json={"username": user, "password": "nope"})
    r = c.post("/api/admin/login", json={"username": "ana", "password": PASSWORD})
    assert r.status_code == 429
    # The browser's form shows the limit as a message.
    r = c.get("/admin/login")
    token = re.search(r'name="csrf_token" value="([^"]+)"', r.text).group(1)
    r = c.post("/admin/login", data={"username": "ana", "password": PASSWORD,
                                     "csrf_token": token})
    assert r.status_code == 429 and "too many failed logins" in r.text


def test_session_cookie_flags_and_logout(env: AdminEnv, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    c = TestClient(env.app)
    r = c.post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "secure" not in cookie
    assert count(env, "select count(*) from admin_sessions") == 1
    token = c.cookies["psn_admin"]
    with sa.create_engine(env.url).connect() as conn:  # only the token's hash is stored
        assert conn.execute(sa.text("select count(*) from admin_sessions where token_hash = :t"),
                            {"t": token}).scalar() == 0
    r = c.post("/api/admin/logout", headers={"X-CSRF-Token": r.json()["csrf_token"]})
    assert r.status_code == 200
    assert count(env, "select count(*) from admin_sessions") == 0
    stolen = TestClient(env.app, cookies={"psn_admin": token})
    assert stolen.get("/api/admin/me").status_code == 401
    monkeypatch.setenv("PSNLAB_SECURE_COOKIES", "true")
    get_settings.cache_clear()
    r = TestClient(env.app).post("/api/admin/login", json={"username": "eve",
                                                           "password": PASSWORD})
    assert "secure" in r.headers["set-cookie"].lower()


def test_a_one_time_password_must_be_replaced_first(env: AdminEnv) -> None:
    r = env.post("ada", "/api/admin/accounts", {"username": "newbie", "role": "experimenter"})
    assert r.status_code == 201
    otp = r.json()["one_time_password"]
    c = TestClient(env.app)
    r = c.post("/api/admin/login", json={"username": "newbie", "password": otp})
    assert r.json()["must_change_password"] is True
    csrf = r.json()["csrf_token"]
    assert c.get("/api/admin/studies").status_code == 403
    assert c.get("/admin", follow_redirects=False).headers["location"] == "/admin/password"
    r = c.post("/api/admin/password", json={"current": otp, "new": "short"},
               headers={"X-CSRF-Token": csrf})
    assert r.status_code == 422 and "12 characters" in r.json()["detail"]
    r = c.post("/api/admin/password", json={"current": otp, "new": "a-long-new-password"},
               headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200
    assert c.get("/api/admin/studies").status_code == 200
    assert TestClient(env.app).post("/api/admin/login", json={
        "username": "newbie", "password": otp}).status_code == 401
    # A deactivated account's sessions stop working at once.
    r = env.post("ada", "/api/admin/accounts")  # missing body: 422, nothing created
    assert r.status_code == 422
    accounts = env.client("ada").get("/api/admin/accounts").json()
    newbie = next(a for a in accounts if a["username"] == "newbie")
    assert env.post("ada", f"/api/admin/accounts/{newbie['id']}/active",
                    {"active": False}).status_code == 200
    assert c.get("/api/admin/studies").status_code == 401
