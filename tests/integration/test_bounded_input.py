"""Bounded input: a body over its route class's limit is answered 413 before it is read (a
declared length at once, a chunked body as soon as it passes the limit), an upload without a
session is refused before its body is read, the audit log's payloads stay under their cap,
a step's payload is held to its schema, and repeated submissions are bounded per participant."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, text

from server.config import Settings, get_settings
from server.storage import db, repo
from server.storage.event_payloads import capped, size
from server.storage.models import Event
from server.study import engine
from server.study.protocol import parse_protocol
from server.testing.harness import LiveServer

PROTOCOL = Path("tests/data/short_racing.yaml")
MB = 1024 * 1024
SYSCHECK = {"webgl": True, "fps_median": 60.0, "fps_p5": 50.0, "window_w": 1280,
            "window_h": 800, "rtt_ms": 20.0}  # fmt: skip


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _headers_only(port: int, path: str, length: int, extra: str = "") -> tuple[int, bytes, float]:
    """Send a request's headers declaring a `length`-byte body, and nothing of the body; wait
    for the answer. (status, answer, seconds). The server's answer is proof that it did not
    wait for the body: not one byte of it was ever sent."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(
            (
                f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                f"Content-Type: application/json\r\nContent-Length: {length}\r\n{extra}\r\n"
            ).encode()
        )
        answer = b""
        while b"\r\n\r\n" not in answer or not _complete(answer):
            chunk = sock.recv(65536)
            if not chunk:
                break
            answer += chunk
        elapsed = time.monotonic() - t0
        status = int(answer.split(b" ", 2)[1])
        # then the server closes the connection: it will not read a body on it
        sock.settimeout(30)
        rest = b""
        while chunk := sock.recv(65536):
            rest += chunk
        return status, answer + rest, elapsed


def _complete(answer: bytes) -> bool:
    head, _, body = answer.partition(b"\r\n\r\n")
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            return len(body) >= int(line.split(b":")[1])
    return False


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[LiveServer, list[str]]]:
    srv = LiveServer(
        f"sqlite:///{tmp_path / 'db.sqlite'}", tmp_path / "host.log", {"PSNLAB_VIEWS": "false"}
    )
    codes = srv.create_study(str(PROTOCOL), 2)
    srv.start()
    try:
        yield srv, codes
    finally:
        srv.stop()


def test_a_20_mb_body_is_refused_before_it_is_read(server, artifacts: Path) -> None:
    srv, codes = server
    assert srv.proc is not None
    pid = srv.proc.pid
    path = f"/api/p/{codes[0]}/steps/consent"
    httpx.post(srv.base + path, json={"payload": {}}, timeout=60)  # the route warmed up
    before = _rss_kib(pid)
    status, answer, elapsed = _headers_only(srv.port, path, 20 * MB)
    assert status == 413, answer
    assert b"over 256 KiB (participant requests)" in answer
    assert b"connection: close" in answer.lower()
    # four at once, as in the report that took the app to ~975 MB
    results: list[tuple[int, bytes, float]] = []
    threads = [
        threading.Thread(target=lambda: results.append(_headers_only(srv.port, path, 100 * MB)))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert [r[0] for r in results] == [413] * 4
    # a staff route's body: refused before the session is even looked at
    admin = _headers_only(srv.port, "/api/admin/studies/1/links", 200 * MB)
    assert admin[0] == 413 and b"(admin requests)" in admin[1]
    # an upload without a session: its body (under the limit) is never asked for
    upload = _headers_only(srv.port, "/api/admin/studies", 300 * 1024)
    assert upload[0] == 401, upload[1]
    grown_kib = _rss_kib(pid) - before
    assert grown_kib < 20 * 1024, grown_kib  # generous: nothing of a body was read
    (artifacts / "body_limits.json").write_text(
        json.dumps(
            {
                "413_after_s": round(elapsed, 3),
                "four_at_once_s": [round(r[2], 3) for r in results],
                "rss_growth_kib": grown_kib,
                "body_bytes_sent": 0,
            }
        )
    )


def _app_scope(path: str, kind: bytes) -> dict[str, Any]:
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"test"),
            (b"content-type", kind),
            (b"transfer-encoding", b"chunked"),
        ],
        "client": ("127.0.0.1", 5000),
        "server": ("test", 80),
        "state": {},
    }


def test_a_chunked_body_is_read_only_up_to_the_limit(sqlite_url: str, monkeypatch) -> None:
    """No Content-Length (chunked): the app pulls the body through the limit's counter and
    stops at the first chunk past the limit (driven as raw ASGI, so every chunk it pulls is
    counted here)."""
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    from server.app import create_app

    app = create_app(with_view=False)
    chunk, total = 64 * 1024, 20 * MB
    limit = Settings().max_body_participant
    for path, kind in (
        ("/api/p/some-code/steps/consent", b"application/json"),
        ("/api/admin/login", b"application/json"),
        ("/admin/login", b"application/x-www-form-urlencoded"),
        ("/admin/studies", b"multipart/form-data; boundary=x"),
    ):
        pulled, sent = 0, []

        async def receive() -> dict[str, Any]:
            nonlocal pulled
            pulled += chunk
            return {"type": "http.request", "body": b"x" * chunk, "more_body": pulled < total}

        async def send(message: dict[str, Any], sent: list[Any] = sent) -> None:
            sent.append(message)

        asyncio.run(app(_app_scope(path, kind), receive, send))
        start = next(m for m in sent if m["type"] == "http.response.start")
        cap = limit if path.startswith("/api/p") else Settings().max_body_admin
        if path == "/admin/studies":  # an upload: no session, so not one chunk is read
            assert start["status"] == 401 and pulled == 0
            continue
        assert start["status"] == 413, (path, sent)
        assert pulled <= cap + chunk, (path, pulled)  # not 20 MB: one chunk past the limit
    get_settings.cache_clear()


@pytest.fixture
def client(sqlite_url: str, monkeypatch) -> Iterator[tuple[TestClient, str, list[str]]]:
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    monkeypatch.setenv("PSNLAB_PARTICIPANT_WRITES_PER_MIN", "1")  # no refill during a test
    monkeypatch.setenv("PSNLAB_PARTICIPANT_WRITES_BURST", "40")
    get_settings.cache_clear()
    text_ = PROTOCOL.read_text()
    with db.session_scope(sqlite_url) as s:
        st = repo.create_study(s, parse_protocol(text_, "p.yaml"), text_)
        codes = [p.code for p in repo.create_participants(s, st, 3)]
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        yield c, sqlite_url, codes
    get_settings.cache_clear()


def _largest_payload(url: str) -> int:
    with db.session_scope(url) as s:
        return max(size(p) for p in s.scalars(select(Event.payload)) if p is not None)


def test_payloads_are_held_to_their_schema_and_capped(client) -> None:
    c, url, codes = client
    code = codes[0]
    # a 200 KB extra field (under the body limit): refused by the step's schema, not stored
    r = c.post(
        f"/api/p/{code}/steps/consent",
        json={"payload": {"agree": True, "note": "n" * 200_000}},
    )
    assert r.status_code == 422 and "payload.note: unknown field" in r.json()["detail"]
    r = c.post(f"/api/p/{code}/steps/consent", json={"payload": {"agree": "yes"}})
    assert r.status_code == 422 and "payload.agree" in r.json()["detail"]
    assert c.get(f"/api/p/{code}").json()["step"] == "consent"  # nothing happened
    assert (
        c.post(f"/api/p/{code}/steps/consent", json={"payload": {"agree": True}}).status_code == 200
    )
    r = c.post(f"/api/p/{code}/steps/instructions", json={"payload": {"x": 1}})
    assert r.status_code == 422
    with db.session_scope(url) as s:
        consent = s.scalar(select(Event.payload).where(Event.action == "step.consent.done"))
        assert consent == {"agree": True}
    # whatever a caller puts in, a stored payload is never above the cap
    cap = get_settings().event_payload_max
    huge = {"blob": "b" * (20 * MB), "n": 1}
    assert capped(huge) == {"truncated": True, "bytes": size(huge), "keys": ["blob", "n"]}
    with db.session_scope(url) as s:
        repo.log_event(s, "system", "test.huge", payload=huge)
    with db.session_scope(url) as s:
        stored = s.scalar(select(Event.payload).where(Event.action == "test.huge"))
        assert stored["truncated"] and size(stored) <= cap
        biggest = s.execute(text("select max(length(payload)) from events")).scalar()
    assert biggest <= cap and _largest_payload(url) <= cap


def test_repeated_submissions_are_bounded_per_participant(client) -> None:
    c, url, codes = client
    code = codes[1]
    # the system check: re-runs during consent replace it, at most PSNLAB_SYSTEM_CHECKS_MAX
    answers = [
        c.post(f"/api/p/{code}/system-check", json={**SYSCHECK, "frames": i}).status_code
        for i in range(25)
    ]
    most = get_settings().system_checks_max
    assert answers == [200] * most + [429] * (25 - most)
    with db.session_scope(url) as s:
        n = s.scalar(
            select(func.count()).select_from(Event).where(Event.action == "system_check.done")
        )
        assert n == most
        p = repo.participant_by_code(s, code)
        assert p.system_check["runs"] == most and p.system_check["report"]["frames"] == most - 1
    # a trial's complete client report is recorded (and audited) once
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, codes[2])
        p.current_step, p.status = 3, "active"
        tid = engine.start_trial(s, engine.context(s, p)).id
    report = {"complete": True, "frames": 10, "user_agent": "test"}
    stored = [
        c.post(f"/api/p/{codes[2]}/trials/{tid}/client", json=report).json()["stored"]
        for _ in range(5)
    ]
    assert stored == [True, False, False, False, False]
    with db.session_scope(url) as s:
        n = s.scalar(
            select(func.count()).select_from(Event).where(Event.action == "trial.client_conditions")
        )
        assert n == 1
    # and every changing request of one link is rate limited (here 40, then none refilled):
    # the 25 system checks above spent 25 of this link's
    statuses = [c.post(f"/api/p/{code}/withdraw", json={"confirm": False}).status_code
                for _ in range(20)]  # fmt: skip
    assert statuses.count(422) == 40 - 25 and statuses.count(429) == 20 - (40 - 25)
    r = c.post(f"/api/p/{code}/withdraw", json={"confirm": False})
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
    assert "too many requests" in r.json()["detail"]
    # reads are not limited, and another link has its own allowance
    assert c.get(f"/api/p/{code}").status_code == 200
    assert (
        c.post(f"/api/p/{codes[0]}/steps/consent", json={"payload": {"agree": True}}).status_code
        == 200
    )
