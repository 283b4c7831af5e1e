"""The reminder sender against a real SMTP server on 127.0.0.1 (tests/support/smtp.py, started
here): one reminder per open window and participant, to the address they left, with their
link; the dashboard's explicit resend; a server that refuses the message leaves the reminder
to the next run; `psnlab reminders send` as cron would run it."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.config import get_settings
from server.storage import db
from server.storage.models import Event, ParticipantSession
from server.study import clock, reminders
from server.testing.harness import run_psnlab
from tests.integration.test_sessions import (
    PROTOCOL,
    H,
    _staff,
    _state,
    _study,
    _through_session_1,
)
from tests.support.smtp import SmtpServer


@pytest.fixture
def smtp() -> Iterator[SmtpServer]:
    server = SmtpServer().start()
    yield server
    server.stop()


@pytest.fixture
def app(
    sqlite_url: str, tmp_path: Path, smtp: SmtpServer, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[TestClient, str, Path, dict[str, str]]]:
    clock_path = tmp_path / "clock"
    clock.write_offset(clock_path, 0)
    env = {
        "DATABASE_URL": sqlite_url,
        "PSNLAB_CLOCK_FILE": str(clock_path),
        "PSNLAB_SMTP_HOST": "127.0.0.1",
        "PSNLAB_SMTP_PORT": str(smtp.port),
        "PSNLAB_SMTP_USERNAME": smtp.user,
        "PSNLAB_SMTP_PASSWORD": smtp.password,
        "PSNLAB_SMTP_FROM": "PSN Lab <lab@example.org>",
        "PSNLAB_SMTP_SECURITY": "none",
        "PSNLAB_PUBLIC_URL": "https://study.example.org",
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    get_settings.cache_clear()
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        yield c, sqlite_url, clock_path, env
    get_settings.cache_clear()


def _ready(c: TestClient, url: str, codes: list[str], addresses: list[str]) -> None:
    for code, address in zip(codes, addresses, strict=True):
        _through_session_1(url, code)
        r = c.post(f"/api/p/{code}/reminder-address", json={"address": address})
        assert r.status_code == 200, r.text


def test_one_reminder_per_open_window_to_the_address_left(app, smtp: SmtpServer) -> None:
    c, url, clock_path, _ = app
    code, other = _study(url, PROTOCOL.read_text(), 2)
    _ready(c, url, [code, other], ["ann@example.org", "bob@example.org"])
    link = lambda k: f"https://study.example.org/p/{k}"  # noqa: E731
    res = reminders.send_due(db.session_scope, 1, link)
    assert (res.sent, res.failed) == (0, 0) and smtp.messages == []  # not open yet
    clock.write_offset(clock_path, 25 * H)
    res = reminders.send_due(db.session_scope, 1, link, "Europe/Berlin")
    assert (res.sent, res.failed) == (2, 0)
    by_to = {m.rcpt_to[0]: m for m in smtp.messages}
    assert set(by_to) == {"ann@example.org", "bob@example.org"}
    msg = by_to["ann@example.org"]
    assert msg.user == "lab" and msg.mail_from == "lab@example.org"
    email = msg.message
    assert email["Subject"] == "Sessions racing test: Day 2 is open"
    body = email.get_content()
    assert f"https://study.example.org/p/{code}" in body and other not in body
    assert "session 2 of 2" in body and "CET" in body
    assert reminders.send_due(db.session_scope, 1, link).sent == 0  # once per window
    with db.session_scope(url) as s:
        sent = s.scalars(select(Event).where(Event.action == "reminders.sent")).all()
        assert len(sent) == 2 and all("example.org" not in str(e.payload) for e in sent)
        assert set(s.scalars(select(ParticipantSession.reminders_sent))) == {0, 1}


def test_a_refused_message_is_sent_by_the_next_run(app, smtp: SmtpServer) -> None:
    c, url, clock_path, _ = app
    (code,) = _study(url, PROTOCOL.read_text(), 1)
    _ready(c, url, [code], ["ann@example.org"])
    clock.write_offset(clock_path, 25 * H)
    link = lambda k: f"https://study.example.org/p/{k}"  # noqa: E731
    smtp.refuse_data = True
    res = reminders.send_due(db.session_scope, 1, link)
    assert (res.sent, res.failed) == (0, 1) and res.errors and "example.org" not in res.errors[0]
    smtp.refuse_data = False
    assert reminders.send_due(db.session_scope, 1, link).sent == 1
    assert [m.rcpt_to for m in smtp.messages] == [["ann@example.org"]]


def test_the_dashboard_sends_and_lists_a_reminder(app, smtp: SmtpServer) -> None:
    c, url, clock_path, _ = app
    (code,) = _study(url, PROTOCOL.read_text(), 1)
    _ready(c, url, [code], ["ann@example.org"])
    csrf = _staff(c, url)
    clock.write_offset(clock_path, 25 * H)
    day: dict[str, Any] = c.get("/api/admin/studies/1/sessions").json()
    (row,) = day["rows"]
    assert day["sender"] and row["category"] == "due" and row["address"] == "a***@example.org"
    r = c.post(
        f"/api/admin/studies/1/sessions/{row['participant_id']}/2/remind",
        headers={"X-CSRF-Token": csrf},
    )
    assert r.status_code == 200 and r.json() == {"sent_to": "a***@example.org"}
    assert len(smtp.messages) == 1
    row = c.get("/api/admin/studies/1/sessions").json()["rows"][0]
    assert row["reminders_sent"] == 1 and row["reminded_at"]
    # without the token the sender is not reached
    r = c.post(f"/api/admin/studies/1/sessions/{row['participant_id']}/2/remind")
    assert r.status_code == 403 and len(smtp.messages) == 1
    assert _state(c, code)["session"]["state"] == "open"


def test_the_reminders_command_sends_what_is_due(app, smtp: SmtpServer) -> None:
    c, url, clock_path, env = app
    (code,) = _study(url, PROTOCOL.read_text(), 1)
    _ready(c, url, [code], ["ann@example.org"])
    clock.write_offset(clock_path, 25 * H)
    run_env = {**os.environ, **env}
    dry = run_psnlab("reminders", "send", "--dry-run", env=run_env)
    assert dry.returncode == 0 and "would send 1" in dry.stdout and smtp.messages == []
    res = run_psnlab("reminders", "send", "--study", "1", env=run_env)
    assert res.returncode == 0, res.stderr
    assert "sent 1, failed 0" in res.stdout and len(smtp.messages) == 1
    assert f"https://study.example.org/p/{code}" in smtp.messages[0].message.get_content()
    off = run_psnlab("reminders", "send", env={**run_env, "PSNLAB_SMTP_HOST": ""})
    assert off.returncode == 2 and "PSNLAB_SMTP_HOST" in off.stderr
