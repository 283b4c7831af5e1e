"""Open links that hold: arrivals and new places are rate limited per client address and per
study link, a panel identifier is one place whatever its spelling, an MTurk preview makes
nothing in any spelling, a study's places are capped, and trials started with nobody connected
give their workers back after the reconnect grace."""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.config import get_settings
from server.storage import db, repo
from server.storage.models import Participant, Trial
from server.study.protocol import parse_protocol
from tests.support.waiting import wait_until

PANEL = Path("tests/data/panel_racing.yaml").read_text()
MTURK = PANEL.replace(
    "recruitment:\n  panel: prolific",
    "recruitment:\n  panel: mturk",
).replace("code={completion_code}", "code={completion_code}&w={workerId}")
# A trial far longer than its reconnect grace: without the grace a socket-less start would
# hold its worker for a minute.
LONG_TRIAL = """name: Socket-less starts
task: racing
conditions: [none]
texts: {consent: Consent., instructions: Instructions.}
phases:
  - {name: baseline, trials: 1, assistance: none}
trial: {time_limit_s: 60, countdown_s: 0.5, reconnect_grace_s: 3}
"""


def _study(url: str, text: str, links: int = 0) -> tuple[int, str | None, list[str]]:
    with db.session_scope(url) as s:
        st = repo.create_study(s, parse_protocol(text, "p.yaml"), text, seed=5)
        return st.id, st.link_token, [p.code for p in repo.create_participants(s, st, links)]


def _places(url: str, study_id: int) -> int:
    with db.session_scope(url) as s:
        return s.scalar(
            select(func.count()).select_from(Participant).where(Participant.study_id == study_id)
        )


@pytest.fixture
def app(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[object, str]]:
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    from server.app import create_app

    application = create_app(with_view=False)
    with TestClient(application):  # the lifespan (Live) runs while the test does
        yield application, sqlite_url
    get_settings.cache_clear()


def _from(application: object, address: str) -> TestClient:
    return TestClient(application, client=(address, 40000))  # type: ignore[arg-type]


def _arrive(c: TestClient, token: str, pid: str, **more: str) -> tuple[int, str]:
    params = {"PROLIFIC_PID": pid, "STUDY_ID": "s", "SESSION_ID": "x", **more}
    r = c.get(f"/s/{token}", params=params, follow_redirects=False)
    return r.status_code, r.headers.get("location", r.headers.get("retry-after", ""))


def test_300_arrivals_with_random_ids_from_one_address_are_limited(app) -> None:
    application, url = app
    sid, token, _ = _study(url, PANEL)
    assert token
    settings = get_settings()
    attacker = _from(application, "203.0.113.7")
    t0 = time.monotonic()
    answers = [_arrive(attacker, token, secrets.token_hex(12))[0] for _ in range(300)]
    elapsed = time.monotonic() - t0
    made = _places(url, sid)
    # new places per address: the bucket's burst (10), refilled by one every 60 s at most
    allowed = settings.open_link_new_per_address + int(
        elapsed / (settings.open_link_address_window_s / settings.open_link_new_per_address)
    )
    assert answers.count(303) == made and settings.open_link_new_per_address <= made <= allowed
    assert answers.count(429) == 300 - made
    r = attacker.get(f"/s/{token}", params={"PROLIFIC_PID": "abc", "STUDY_ID": "s"})
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
    assert "Too many new participants" in r.text
    # somebody else, from another address, still gets a place; and the attacker's places
    # are still theirs to come back to
    status, location = _arrive(
        _from(application, "198.51.100.4"), token, "5f1a2b3c4d5e6f7a8b9c0d1e"
    )
    assert status == 303 and location.startswith("/p/")
    assert _places(url, sid) == made + 1


def test_new_places_of_one_link_are_limited_whatever_the_addresses(
    app, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PSNLAB_OPEN_LINK_NEW_PER_TOKEN", "5")
    monkeypatch.setenv("PSNLAB_OPEN_LINK_TOKEN_WINDOW_S", "3600")
    get_settings.cache_clear()
    from server.app import create_app

    application = create_app(with_view=False)
    _, url = app
    sid, token, _ = _study(url, PANEL)
    assert token
    answers = [
        _arrive(_from(application, f"192.0.2.{i}"), token, f"pid{i:05d}")[0] for i in range(1, 9)
    ]
    assert answers == [303] * 5 + [429] * 3 and _places(url, sid) == 5


def test_one_panel_id_is_one_place_in_every_spelling(app) -> None:
    application, url = app
    sid, token, _ = _study(url, PANEL)
    c = _from(application, "198.51.100.9")
    pid = "5F1A2B3C4D5E6F7A8B9C0D1E"
    places = {
        _arrive(c, token, spelling)[1]
        for spelling in (pid, pid.lower(), "5f1A2b3C4d5E6f7A8b9C0d1E")
    }
    assert len(places) == 1 and _places(url, sid) == 1
    with db.session_scope(url) as s:
        (p,) = s.scalars(select(Participant).where(Participant.study_id == sid))
        assert p.panel_pid == pid.lower() and p.panel_params["PROLIFIC_PID"] == pid.lower()
    # MTurk: worker ids are upper case; a preview makes nothing, however it is spelled
    sid, token, _ = _study(url, MTURK)
    assert token

    def mturk(worker: str, assignment: str) -> int:
        r = c.get(
            f"/s/{token}",
            params={"workerId": worker, "assignmentId": assignment, "hitId": "H1"},
            follow_redirects=False,
        )
        return r.status_code

    for preview in ("ASSIGNMENT_ID_NOT_AVAILABLE", "assignment_id_not_available",
                    "Assignment_Id_Not_Available"):  # fmt: skip
        assert mturk("A1B2C3", preview) == 400
    assert _places(url, sid) == 0
    assert mturk("a1b2c3", "3XYZ") == 303 and mturk("A1B2C3", "3XYZ") == 303
    with db.session_scope(url) as s:
        (p,) = s.scalars(select(Participant).where(Participant.study_id == sid))
        assert p.panel_pid == "A1B2C3"


def test_a_study_holds_at_most_its_cap_of_places(app) -> None:
    application, url = app
    text = PANEL.replace("  redirect_after_s: 2", "  redirect_after_s: 2\n  max_places: 3")
    sid, token, _ = _study(url, text)
    answers = [_arrive(_from(application, f"192.0.2.{i}"), token, f"p{i}")[0] for i in range(5)]
    assert answers == [303, 303, 303, 410, 410] and _places(url, sid) == 3
    full = _from(application, "192.0.2.77").get(
        f"/s/{token}", params={"PROLIFIC_PID": "late"}, follow_redirects=False
    )
    assert "This study is full" in full.text
    assert _arrive(_from(application, "192.0.2.88"), token, "p1")[0] == 303  # theirs, still
    # a place given up (withdrawn) is a place again
    with db.session_scope(url) as s:
        s.scalar(select(Participant).where(Participant.panel_pid == "p1")).status = "withdrawn"
    assert _arrive(_from(application, "192.0.2.99"), token, "p9")[0] == 303
    # the cap from a target: target_n plus its margin (at least the margin's minimum)
    proto = parse_protocol(PANEL.replace("  redirect_after_s: 2", "  target_n: 60"), "p.yaml")
    assert proto.recruitment is not None
    assert proto.recruitment.place_cap(0.25, 10, 1000) == 75
    assert proto.recruitment.place_cap(0.0, 10, 1000) == 70
    assert parse_protocol(PANEL, "p.yaml").recruitment.place_cap(0.25, 10, 1000) == 1000


def test_socket_less_trial_starts_give_their_workers_back_after_the_grace(
    sqlite_url: str, monkeypatch: pytest.MonkeyPatch, artifacts: Path
) -> None:
    """Eight participants start a trial and never open the control socket: they take every
    worker; a real participant is turned away (503) and starts within the grace plus 5 s,
    because each socket-less trial is interrupted (`disconnected`) once the grace has passed
    and its worker released at once."""
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    monkeypatch.setenv("PSNLAB_MAX_WORKERS", "8")
    monkeypatch.setenv("PSNLAB_PROCESS_PER_PARTICIPANT", "false")  # cheap hosts, same rules
    get_settings.cache_clear()
    _, _, codes = _study(sqlite_url, LONG_TRIAL, 9)
    grace = 3.0
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        live = c.app.state.live  # type: ignore[attr-defined]
        for code in codes:
            for step, payload in (("consent", {"agree": True}), ("instructions", {})):
                assert c.post(f"/api/p/{code}/steps/{step}", json={"payload": payload}).is_success
            assert c.post(f"/api/p/{code}/steps/controls", json={"payload": {}}).is_success
        for code in codes[:8]:  # a script that starts and goes
            r = c.post(f"/api/p/{code}/trial", json={})
            assert r.status_code == 200 and r.json()["trial"]["running"], r.text
        assert live.worker_counts() == {"workers": 8, "max_workers": 8}
        real = codes[8]
        with c.websocket_connect(f"/ws/p/{real}"):  # the real participant's page
            first = c.post(f"/api/p/{real}/trial", json={})
            turned_away = time.monotonic()
            assert first.status_code == 503 and first.json()["busy"]

            def started() -> bool:
                return c.post(f"/api/p/{real}/trial", json={}).status_code == 200

            wait_until(started, 60, "the real participant starts", interval=0.2)
            waited = time.monotonic() - turned_away
        assert waited <= grace + 5, waited
        with db.session_scope(sqlite_url) as s:
            scripts = [repo.participant_by_code(s, code).id for code in codes[:8]]

        def ends() -> list[tuple[str, str | None]]:
            with db.session_scope(sqlite_url) as s:
                rows = s.scalars(select(Trial).where(Trial.participant_id.in_(scripts)))
                return [(t.status, t.end_reason) for t in rows]

        # each of the eight ends at its own grace; then only the real participant's is left
        wait_until(lambda: all(status != "running" for status, _ in ends()), 60, "all ended")
        assert ends() == [("interrupted", "disconnected")] * 8
        wait_until(lambda: live.worker_counts()["workers"] == 1, 30, "workers released")
        (artifacts / "socketless_starts.json").write_text(
            f'{{"grace_s": {grace}, "real_participant_started_after_s": {waited:.2f}}}'
        )
    get_settings.cache_clear()
