"""Forwarded addresses through the shipped nginx configuration: nginx sets X-Forwarded-For to
the address it sees (never appends to what the client sent), so a forged header reaches
neither the audit log nor the login back-off, even when PSNLAB_TRUSTED_PROXIES includes the
clients' own network (a lab LAN inside the private ranges compose trusts)."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import sqlalchemy as sa

from server.bench.nginx import TEMPLATE, Nginx
from server.security import forwarded_client, parse_networks
from server.storage import db, repo
from server.testing.harness import LiveServer
from tests.integration.admin_support import PASSWORD, password_hash
from tests.support.waiting import wait_until

FORGED = "203.0.113."  # every forged address is in TEST-NET-3


def test_the_template_sets_the_header_and_never_appends() -> None:
    conf = TEMPLATE.read_text()
    assert "proxy_set_header X-Forwarded-For $remote_addr;" in conf
    assert "$proxy_add_x_forwarded_for" not in conf
    # what the app makes of it: the right-most address not in its trusted list; with the
    # header nginx sends, that is the client, whatever the client forged
    lan = parse_networks("127.0.0.0/8, 10.0.0.0/8")
    assert forwarded_client("127.0.0.1", ["10.1.2.3"], lan) == "10.1.2.3"
    # appended (what the template used to do) the forged entry would have won
    assert forwarded_client("127.0.0.1", [f"{FORGED}9, 10.1.2.3"], lan) == f"{FORGED}9"


def _ips(url: str) -> list[str]:
    with sa.create_engine(url).connect() as c:
        rows = c.execute(
            sa.text(
                "select actor, payload from events where action in "
                "('auth.login', 'auth.login_failed') order by id"
            )
        ).all()
    out = []
    for actor, payload in rows:
        p = payload if isinstance(payload, dict) or payload is None else json.loads(payload)
        out.append(actor.removeprefix("ip:") if actor.startswith("ip:") else (p or {}).get("ip"))
    return out


def test_a_forged_forwarded_for_never_reaches_the_audit_log(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    db.upgrade(url)
    with db.session_scope(url) as s:
        for user in ("eve", "ada"):
            repo.create_experimenter(s, user, password_hash(), "experimenter")
            repo.log_event(s, f"experimenter:{user}", "account.password_changed")
    # the trusted list includes the clients' own network (here: loopback, where the test's
    # client, nginx and the app all are)
    server = LiveServer(
        url,
        tmp_path / "host.log",
        {"PSNLAB_VIEWS": "false", "PSNLAB_TRUSTED_PROXIES": "127.0.0.0/8"},
    )
    server.start()
    try:
        with (
            Nginx([f"127.0.0.1:{server.port}"]) as proxy,
            httpx.Client(base_url=proxy.base, timeout=60) as http,
        ):

            def login(user: str, password: str, i: int) -> httpx.Response:
                return http.post(
                    "/api/admin/login",
                    json={"username": user, "password": password},
                    headers={"X-Forwarded-For": f"{FORGED}{i}"},
                )

            # failures from ever-new forged addresses: the client is still one client, held
            # back (429), with a wait that doubles at each failure checked after the last
            # wait (polled: an answer, not a sleep, says when), until it is long (past any
            # slowness of this machine)
            attempt = iter(range(1, 10_000))
            waits: list[int] = []

            def held_back_long() -> bool:
                r = login("eve", "wrong password", next(attempt))
                assert r.status_code in (401, 429), r.text
                if r.status_code == 429:
                    waits.append(int(r.headers["Retry-After"]))
                return bool(waits) and waits[-1] >= 8

            wait_until(held_back_long, 60, "a long back-off", interval=0.2)
            # the right password from yet another forged address waits too: not escaped
            assert login("eve", PASSWORD, 99).status_code == 429
            # another account from the same client: its own (account, client) count is clean,
            # but the client's over all names applies only past 10; it logs in, as itself
            r = login("ada", PASSWORD, 100)
            assert r.status_code == 200, r.text
    finally:
        server.stop()
    ips = _ips(url)
    assert ips and set(ips) == {"127.0.0.1"}, ips  # the address nginx saw, every time
    assert not [ip for ip in ips if ip.startswith(FORGED)]
