"""Access control of the dashboard: sessions, roles, CSRF, login rate limiting, cookies, the
one-time password, and that a participant's code opens nothing under /admin."""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Iterator

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.api import auth
from server.config import get_settings
from server.security import HashBusy
from tests.integration.admin_support import PASSWORD, PROTOCOL_YAML, AdminEnv, make_env

PAGES = [
    "/admin",
    "/admin/studies/1",
    "/admin/participants/1",
    "/admin/trials/1/replay",
    "/admin/audit",
    "/admin/accounts",
]


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    # The first wait of the back-off (1 s) could pass during a slow argon2 check on a busy
    # machine; a minute keeps the tests' waits deterministic.
    monkeypatch.setattr(auth.limiter, "BASE_S", 60.0)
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
            r = client.request(
                method, path, headers=headers, params={"code": code}, json={"reason": "x", "n": 1}
            )
            assert r.status_code == 401, (method, path, r.status_code)
    for path in PAGES + [f"/admin/participants/{pid}"]:
        r = as_cookie.get(path, headers=headers, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")


def test_an_analyst_reads_and_exports_but_cannot_intervene(env: AdminEnv) -> None:
    pid, _ = env.participants[0]
    sid = env.study_id
    ana = env.client("ana")
    for path in (
        "/api/admin/studies",
        f"/api/admin/studies/{sid}/participants",
        f"/api/admin/participants/{pid}",
        "/api/admin/events",
        f"/api/admin/studies/{sid}/export/participants.csv",
        f"/admin/studies/{sid}",
        f"/admin/participants/{pid}",
        "/admin/audit",
    ):
        assert ana.get(path).status_code == 200, path
    before = (
        count(env, "select count(*) from participants"),
        count(env, "select count(*) from events"),
    )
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
    assert (
        env.post(
            "ana",
            "/api/admin/studies",
            files={"protocol": ("p.yaml", PROTOCOL_YAML.encode())},
            json=None,
        ).status_code
        == 403
    )
    assert (
        count(env, "select count(*) from participants"),
        count(env, "select count(*) from events"),
    ) == before
    assert count(env, "select count(*) from participants where excluded") == 0
    # An experimenter may run studies but not manage accounts.
    assert env.client("eve").get("/api/admin/accounts").status_code == 403
    assert env.client("eve").get("/admin/accounts").status_code == 403


def test_a_request_without_the_csrf_token_changes_nothing(env: AdminEnv) -> None:
    pid, _ = env.participants[0]
    sid = env.study_id
    eve = env.client("eve")
    env.client("ana")  # another session's token is not this session's
    changes = [
        (f"/api/admin/participants/{pid}/exclude", {"reason": "r"}),
        (f"/api/admin/participants/{pid}/condition", {"reason": "r", "condition": "none"}),
        (f"/api/admin/studies/{sid}/links", {"n": 2}),
        (f"/api/admin/studies/{sid}/status", {"status": "closed"}),
    ]
    events = count(env, "select count(*) from events")
    for path, body in changes:
        for headers in ({}, {"X-CSRF-Token": "wrong"}, {"X-CSRF-Token": env.csrf["ana"]}):
            r = eve.post(path, json=body, headers=headers)
            assert r.status_code == 403 and "CSRF" in r.json()["detail"], (path, headers)
    # The form routes: a missing form field is refused just the same.
    r = eve.post("/admin/studies", files={"protocol": ("p.yaml", PROTOCOL_YAML.encode())})
    assert r.status_code == 403
    assert eve.post("/admin/logout", data={}).status_code == 403
    assert eve.get("/api/admin/me").status_code == 200  # still logged in
    assert count(env, "select count(*) from events") == events
    assert count(env, "select count(*) from participants") == 3
    assert count(env, "select count(*) from studies") == 1
    with sa.create_engine(env.url).connect() as c:
        assert c.execute(sa.text("select status from studies")).scalar() == "open"
        assert not c.execute(
            sa.text("select excluded from participants where id = :i"), {"i": pid}
        ).scalar()
    # With the token, the same request works.
    assert (
        env.post("eve", f"/api/admin/studies/{sid}/status", {"status": "closed"}).status_code == 200
    )


def login(c: TestClient, user: str, password: str = PASSWORD, **kw: object):
    return c.post("/api/admin/login", json={"username": user, "password": password}, **kw)


def test_failed_logins_never_lock_the_owner_out(env: AdminEnv) -> None:
    """An attacker failing on `eve` from one client slows down only that client: eve, from a
    client that has not failed, logs in at once, with the right password."""
    attacker = TestClient(env.app, client=("203.0.113.9", 40000))
    free = auth.limiter.PAIR_FREE
    for _ in range(free + 1):  # the free failures, then the one that starts the back-off
        assert login(attacker, "eve", "nope").status_code == 401
    for password in ("nope", PASSWORD):  # now even the right password waits: 429 at once
        r = login(attacker, "eve", password)
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1, r.text
    assert (
        count(env, "select count(*) from events where action = 'auth.login_failed'") == free + 1
    )  # the waiting attempts were not even checked
    owner = TestClient(env.app, client=("198.51.100.7", 40000))
    r = login(owner, "eve")
    assert r.status_code == 200, r.text
    assert owner.get("/api/admin/me").json()["username"] == "eve"
    # The attacker's client is not locked out of other accounts either (its own limit is
    # CLIENT_FREE failures over all names).
    assert login(attacker, "ana").status_code == 200
    # The browser's form shows the wait as a message, with its Retry-After.
    r = attacker.get("/admin/login")
    token = re.search(r'name="csrf_token" value="([^"]+)"', r.text).group(1)
    r = attacker.post(
        "/admin/login", data={"username": "eve", "password": PASSWORD, "csrf_token": token}
    )
    assert r.status_code == 429 and "too many failed logins" in r.text
    assert int(r.headers["Retry-After"]) >= 1


def test_one_client_guessing_many_names_waits(env: AdminEnv) -> None:
    c = TestClient(env.app, client=("203.0.113.10", 40000))
    for i in range(auth.limiter.CLIENT_FREE + 1):  # each name once: no (name, client) limit
        assert login(c, f"u{i}", "nope").status_code == 401
    r = login(c, "ana")
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1


def test_an_unknown_user_costs_a_hash_and_a_busy_hasher_answers_503(
    env: AdminEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[str] = []
    real = auth.verify_login

    def counting(password_hash: str, password: str) -> bool:
        calls.append(password_hash)
        return real(password_hash, password)

    monkeypatch.setattr(auth, "verify_login", counting)
    c = TestClient(env.app, client=("198.51.100.8", 40000))
    assert login(c, "nobody", "nope").status_code == 401
    assert login(c, "eve", "nope").status_code == 401
    assert len(calls) == 2 and calls[0].startswith("$argon2id$")  # the same work for both

    def busy(password_hash: str, password: str) -> bool:
        raise HashBusy()

    monkeypatch.setattr(auth, "verify_login", busy)
    r = login(c, "eve")
    assert r.status_code == 503 and r.headers["Retry-After"] == "2"
    failed = count(env, "select count(*) from events where action = 'auth.login_failed'")
    assert failed == 2  # a refusal for load is no failure


def _login_ips(env: AdminEnv, action: str) -> list[str]:
    with sa.create_engine(env.url).connect() as c:
        rows = c.execute(
            sa.text("select actor, payload from events where action = :a order by id"),
            {"a": action},
        ).all()
    if action == "auth.login_failed":
        return [actor.removeprefix("ip:") for actor, _ in rows]
    return [(p if isinstance(p, dict) else json.loads(p))["ip"] for _, p in rows]


def test_a_forged_forwarded_for_changes_nothing_without_trusted_proxies(env: AdminEnv) -> None:
    c = TestClient(env.app, client=("127.0.0.1", 40000))  # loopback: trusted by uvicorn
    for i in range(auth.limiter.PAIR_FREE + 1):
        r = login(c, "eve", "nope", headers={"X-Forwarded-For": f"192.0.2.{i}"})
        assert r.status_code == 401
    r = login(c, "eve", PASSWORD, headers={"X-Forwarded-For": "192.0.2.99"})
    assert r.status_code == 429  # a new forged address is no new client
    assert login(c, "ana", headers={"X-Forwarded-For": "192.0.2.50"}).status_code == 200
    assert set(_login_ips(env, "auth.login_failed")) == {"127.0.0.1"}
    assert _login_ips(env, "auth.login") == ["127.0.0.1"]
    # The same through uvicorn as `psnlab serve` runs it, from a real loopback socket.
    import httpx
    import uvicorn

    from server.commands import UVICORN_OPTIONS

    server = uvicorn.Server(
        uvicorn.Config(env.app, host="127.0.0.1", port=0, lifespan="off", **UVICORN_OPTIONS)
    )  # type: ignore[arg-type]
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        port = server.servers[0].sockets[0].getsockname()[1]
        r = httpx.post(
            f"http://127.0.0.1:{port}/api/admin/login",
            timeout=60,
            json={"username": "eli", "password": PASSWORD},
            headers={"X-Forwarded-For": "192.0.2.77"},
        )
        assert r.status_code == 200, r.text
    finally:
        server.should_exit = True
        thread.join(10)
    assert _login_ips(env, "auth.login")[-1] == "127.0.0.1"


def test_forwarded_for_is_honoured_from_a_trusted_proxy(
    env: AdminEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PSNLAB_TRUSTED_PROXIES", "10.0.0.0/8, 192.0.2.1")
    get_settings.cache_clear()
    proxy = TestClient(env.app, client=("10.1.2.3", 40000))
    # The client forged "6.6.6.6"; the proxy appended the address it saw.
    chain = {"X-Forwarded-For": "6.6.6.6, 198.51.100.20"}
    for _ in range(auth.limiter.PAIR_FREE + 1):
        assert login(proxy, "eve", "nope", headers=chain).status_code == 401
    assert login(proxy, "eve", headers=chain).status_code == 429  # that client waits
    r = login(proxy, "eve", headers={"X-Forwarded-For": "198.51.100.21"})  # another one
    assert r.status_code == 200
    assert set(_login_ips(env, "auth.login_failed")) == {"198.51.100.20"}
    assert _login_ips(env, "auth.login") == ["198.51.100.21"]
    # Not from a trusted peer: the header is ignored.
    other = TestClient(env.app, client=("192.0.2.7", 40000))
    assert login(other, "ana", headers={"X-Forwarded-For": "198.51.100.22"}).status_code == 200
    assert _login_ips(env, "auth.login")[-1] == "192.0.2.7"


def test_psnlab_serve_turns_off_uvicorns_proxy_headers(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvicorn

    from server import commands

    seen: dict[str, object] = {}
    for name in ("PSNLAB_HOST", "PSNLAB_PORT"):  # serve() sets them: restored afterwards
        monkeypatch.setenv(name, "")
    monkeypatch.setattr(commands, "_database_ready", lambda: None)
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    commands.serve()
    get_settings.cache_clear()
    assert seen["proxy_headers"] is False


def test_a_password_change_ends_the_other_sessions(env: AdminEnv) -> None:
    laptop = env.client("eve")
    phone = TestClient(env.app)
    assert login(phone, "eve").status_code == 200
    assert count(env, "select count(*) from admin_sessions") == 2
    r = env.post("eve", "/api/admin/password", {"current": PASSWORD, "new": "a-new-long-password"})
    assert r.status_code == 200, r.text
    assert phone.get("/api/admin/me").status_code == 401  # the other session is gone
    assert laptop.get("/api/admin/me").status_code == 200  # the one that changed it stays
    assert count(env, "select count(*) from admin_sessions") == 1
    # The form route does the same.
    assert login(phone, "eve", "a-new-long-password").status_code == 200
    r = laptop.post(
        "/admin/password",
        data={
            "current": "a-new-long-password",
            "new": "a-third-long-password",
            "repeat": "a-third-long-password",
            "csrf_token": env.csrf["eve"],
        },
        follow_redirects=False,
    )
    assert r.status_code == 303
    assert phone.get("/api/admin/me").status_code == 401
    assert laptop.get("/api/admin/me").status_code == 200
    # Deactivating an account ends its sessions: reactivation does not bring them back.
    eve_id = next(
        a["id"]
        for a in env.client("ada").get("/api/admin/accounts").json()
        if a["username"] == "eve"
    )
    for active in (False, True):
        assert (
            env.post("ada", f"/api/admin/accounts/{eve_id}/active", {"active": active}).status_code
            == 200
        )
    assert laptop.get("/api/admin/me").status_code == 401


def test_pages_carry_a_content_security_policy(env: AdminEnv) -> None:
    from server import app as app_module

    _, code = env.participants[0]
    for path in (f"/p/{code}", "/p/not-a-code", "/admin/login", "/api/admin/me"):
        h = env.anon.get(path).headers
        assert h["content-security-policy"] == app_module.PAGE_CSP, path
        assert "unsafe" not in h["content-security-policy"]
        assert "frame-ancestors 'none'" in h["content-security-policy"]
        assert h["x-content-type-options"] == "nosniff" and h["x-frame-options"] == "DENY"
    assert env.client("eve").get("/admin").headers["content-security-policy"] == app_module.PAGE_CSP
    # The proxied viser views have their own, framed by our pages only.
    for path in ("/view/not-a-token/", "/admin/replay-view/not-a-token/"):
        h = env.anon.get(path).headers
        assert h["content-security-policy"] == app_module.VIEW_CSP, path
        assert "frame-ancestors 'self'" in h["content-security-policy"]
        assert h["x-frame-options"] == "SAMEORIGIN"


def test_our_pages_need_no_inline_script_or_style() -> None:
    """What PAGE_CSP forbids does not occur in our templates: an inline <script>, an on*=
    handler, a style attribute or element, a javascript: URL."""
    from server.config import ROOT

    pages = [*(ROOT / "web" / "admin").glob("*.html"), ROOT / "web" / "participant" / "index.html"]
    assert len(pages) >= 9
    inline = re.compile(
        r"<script(?![^>]*\bsrc=)[^>]*>|\son[a-z]+\s*=|\sstyle\s*=|<style|"
        r"javascript:",
        re.I,
    )
    for page in pages:
        assert not inline.findall(page.read_text(encoding="utf-8")), page


def test_the_api_schema_and_docs_are_for_staff_only(env: AdminEnv) -> None:
    assert env.anon.get("/openapi.json").status_code == 401
    for path in ("/docs", "/redoc"):
        r = env.anon.get(path, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == f"/admin/login?next={path}"
    eve = env.client("eve")
    r = eve.get("/openapi.json")
    assert r.status_code == 200 and "/api/admin/studies" in r.json()["paths"]
    for path in ("/docs", "/redoc"):
        r = eve.get(path)
        assert r.status_code == 200 and "/openapi.json" in r.text
        assert "cdn.jsdelivr.net" in r.headers["content-security-policy"]


def test_session_cookie_flags_and_logout(env: AdminEnv, monkeypatch: pytest.MonkeyPatch) -> None:
    c = TestClient(env.app)
    r = c.post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "secure" not in cookie
    assert count(env, "select count(*) from admin_sessions") == 1
    token = c.cookies["psn_admin"]
    with sa.create_engine(env.url).connect() as conn:  # only the token's hash is stored
        assert (
            conn.execute(
                sa.text("select count(*) from admin_sessions where token_hash = :t"), {"t": token}
            ).scalar()
            == 0
        )
    r = c.post("/api/admin/logout", headers={"X-CSRF-Token": r.json()["csrf_token"]})
    assert r.status_code == 200
    assert count(env, "select count(*) from admin_sessions") == 0
    stolen = TestClient(env.app, cookies={"psn_admin": token})
    assert stolen.get("/api/admin/me").status_code == 401
    monkeypatch.setenv("PSNLAB_SECURE_COOKIES", "true")
    get_settings.cache_clear()
    r = TestClient(env.app).post("/api/admin/login", json={"username": "eve", "password": PASSWORD})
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
    r = c.post(
        "/api/admin/password", json={"current": otp, "new": "short"}, headers={"X-CSRF-Token": csrf}
    )
    assert r.status_code == 422 and "12 characters" in r.json()["detail"]
    r = c.post(
        "/api/admin/password",
        json={"current": otp, "new": "a-long-new-password"},
        headers={"X-CSRF-Token": csrf},
    )
    assert r.status_code == 200
    assert c.get("/api/admin/studies").status_code == 200
    assert (
        TestClient(env.app)
        .post("/api/admin/login", json={"username": "newbie", "password": otp})
        .status_code
        == 401
    )
    # A deactivated account's sessions stop working at once.
    r = env.post("ada", "/api/admin/accounts")  # missing body: 422, nothing created
    assert r.status_code == 422
    accounts = env.client("ada").get("/api/admin/accounts").json()
    newbie = next(a for a in accounts if a["username"] == "newbie")
    assert (
        env.post("ada", f"/api/admin/accounts/{newbie['id']}/active", {"active": False}).status_code
        == 200
    )
    assert c.get("/api/admin/studies").status_code == 401
