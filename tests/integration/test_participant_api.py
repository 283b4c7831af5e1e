"""The participant API's answers to what a browser (or anyone holding a link) may send."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.storage import db, repo
from server.storage.models import Event, Participant, Study
from server.study.protocol import load_protocol


@pytest.fixture
def client(configured_db: str) -> Iterator[tuple[TestClient, list[str], str]]:
    from server.app import create_app

    model, text = load_protocol("tests/data/short_racing.yaml")
    with db.session_scope(configured_db) as s:
        study = repo.create_study(s, model, text, seed=1)
        codes = [p.code for p in repo.create_participants(s, study, 3)]
    with TestClient(create_app(with_view=False)) as c:
        yield c, codes, configured_db


def test_the_way_through_the_steps(client) -> None:
    c, codes, url = client
    code = codes[0]
    assert c.get("/api/p/nope").status_code == 404
    assert c.get("/p/nope").status_code == 404
    assert c.get(f"/api/p/{code}").json()["step"] == "consent"
    # consent must be given; a later step cannot be skipped to
    r = c.post(f"/api/p/{code}/steps/consent", json={"payload": {}})
    assert r.status_code == 422 and "consent" in r.json()["detail"]
    r = c.post(f"/api/p/{code}/steps/controls", json={"payload": {}})
    assert r.status_code == 409 and r.json()["state"]["step"] == "consent"
    assert (
        c.post(f"/api/p/{code}/steps/consent", json={"payload": {"agree": True}}).json()["step"]
        == "instructions"
    )
    # a double click on the old step changes nothing
    r = c.post(f"/api/p/{code}/steps/consent", json={"payload": {"agree": True}})
    assert r.status_code == 409 and r.json()["state"]["step"] == "instructions"
    c.post(f"/api/p/{code}/steps/instructions", json={"payload": {}})
    state = c.post(f"/api/p/{code}/steps/controls", json={"payload": {"device": "k" * 500}}).json()
    assert state["step"] == "trial:0" and state["trial"]["k"] == 1
    # only bots may run faster than real time
    r = c.post(f"/api/p/{code}/trial", json={"time_scale": 10})
    assert r.status_code == 403
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        assert p.consent_at is not None and p.status == "active"
        device = s.scalar(select(Event.payload).where(Event.action == "step.controls.done"))
        assert len(device["device"]) == 40  # bounded
        assert not p.trials  # nothing started


def test_questionnaire_answers_are_validated(client) -> None:
    c, codes, url = client
    code = codes[1]
    with db.session_scope(url) as s:  # skip ahead to the questionnaire
        p = repo.participant_by_code(s, code)
        p.current_step = 5
    assert c.get(f"/api/p/{code}").json()["step"] == "questionnaire"
    # errors name the question as the participant reads it, not its id
    for answers, problem in (
        ({}, "“I feel confident.”: an answer is required"),
        ({"confidence": 9, "learned": "x"}, "from 1 to 5"),
        ({"confidence": 2.5, "learned": "x"}, "from 1 to 5"),
        ({"confidence": True, "learned": "x"}, "from 1 to 5"),
        ({"confidence": 3, "learned": 7}, "text"),
        ({"confidence": 3, "learned": "x", "extra": 1}, "unknown items"),
    ):
        r = c.post(f"/api/p/{code}/steps/questionnaire", json={"payload": {"answers": answers}})
        assert r.status_code == 422 and problem in r.json()["detail"], (answers, r.json())
    r = c.post(
        f"/api/p/{code}/steps/questionnaire",
        json={"payload": {"answers": {"confidence": 3, "learned": "brake earlier"}}},
    )
    assert r.status_code == 200 and r.json()["step"] == "debrief"
    assert len(r.json()["completion_code"]) == 8


def test_closed_recruitment_stops_unused_links_only(client) -> None:
    c, codes, url = client
    started, unused = codes[0], codes[2]
    c.post(f"/api/p/{started}/steps/consent", json={"payload": {"agree": True}})
    with db.session_scope(url) as s:
        s.scalar(select(Study)).status = "closed"
    assert c.get(f"/api/p/{unused}").status_code == 410
    page = c.get(f"/p/{unused}")
    assert page.status_code == 410 and "not recruiting" in page.text
    assert c.get(f"/api/p/{started}").json()["step"] == "instructions"  # carries on
    with db.session_scope(url) as s:
        assert s.scalar(select(Participant).where(Participant.code == unused)).status == "invited"
