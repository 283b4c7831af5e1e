"""Recruitment panels, withdrawal and NASA-TLX through the participant API, on SQLite and
PostgreSQL: the open link's one place per panel identifier, bad link parameters refused
without a trace, the end URLs, the withdrawal's data rules, TLX answers into the export and the
analysis frame."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, insert, select

import analysis
from server.storage import db, export, repo
from server.storage.models import (
    SAMPLE_COLUMNS,
    Event,
    Participant,
    QuestionnaireResponse,
    Sample,
    Study,
    Trial,
    utcnow,
)
from server.study.protocol import load_protocol, parse_protocol

PROTOCOL = Path("tests/data/panel_racing.yaml")
PID = "5f1a2b3c4d5e6f7a8b9c0d1e"  # Prolific's PIDs are 24 hex digits
QUERY = f"PROLIFIC_PID={PID}&STUDY_ID=60aa11bb22cc33dd44ee55ff&SESSION_ID=sess01"


def _study(url: str, text: str, links: int = 0) -> tuple[int, str, list[str]]:
    model = parse_protocol(text, "test")
    with db.session_scope(url) as s:
        st = repo.create_study(s, model, text, seed=3)
        codes = [p.code for p in repo.create_participants(s, st, links)]
        return st.id, st.link_token, codes


@pytest.fixture
def app(configured_db: str) -> Iterator[tuple[TestClient, str]]:
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        yield c, configured_db


def _count(url: str) -> int:
    with db.session_scope(url) as s:
        return s.scalar(select(func.count()).select_from(Participant))


def test_the_open_link_gives_one_place_per_panel_participant(app, caplog) -> None:
    c, url = app
    caplog.set_level(logging.DEBUG)
    sid, token, _ = _study(url, PROTOCOL.read_text())
    assert token and len(token) >= 32
    first = c.get(f"/s/{token}?{QUERY}", follow_redirects=False)
    assert first.status_code == 303 and first.headers["location"].startswith("/p/")
    assert PID not in first.headers["location"]  # the page's address carries no identifier
    again = c.get(f"/s/{token}?{QUERY}&extra=ignored", follow_redirects=False)
    # their place back; a parameter that is not the panel's goes along to the page
    assert again.headers["location"] == first.headers["location"] + "?extra=ignored"
    other = c.get(
        f"/s/{token}?PROLIFIC_PID=otherpid0000000000000000&STUDY_ID=x&SESSION_ID=y",
        follow_redirects=False,
    )
    assert other.status_code == 303 and other.headers["location"] != first.headers["location"]
    with db.session_scope(url) as s:
        ps = list(s.scalars(select(Participant).order_by(Participant.id)))
        assert [p.assignment_index for p in ps] == [0, 1]
        assert ps[0].panel == "prolific" and ps[0].panel_pid == PID
        assert ps[0].panel_params == {
            "PROLIFIC_PID": PID,
            "STUDY_ID": "60aa11bb22cc33dd44ee55ff",
            "SESSION_ID": "sess01",
        }  # `extra` was not kept
        events = [json.dumps(e.payload) for e in s.scalars(select(Event))]
    # the identifiers are in the participant row only: not in the audit log, not in a log line
    assert not [e for e in events if PID in e or "sess01" in e]
    assert "participant.panel_ids" in " ".join(e.action for e in _events(url)) and not [
        r for r in caplog.records if PID in r.getMessage() or PID in str(getattr(r, "fields", ""))
    ]
    page = c.get(first.headers["location"])
    assert page.status_code == 200
    state = c.get("/api" + first.headers["location"]).json()
    assert state["step"] == "consent" and PID not in json.dumps(state)

    # bad parameters: a clear page, and nothing is created
    n = _count(url)
    for query, problem in (
        ("STUDY_ID=x&SESSION_ID=y", "has no PROLIFIC_PID"),
        ("PROLIFIC_PID=", "PROLIFIC_PID is empty"),
        ("PROLIFIC_PID=" + "a" * 129, "longer than 128"),
        ("PROLIFIC_PID=abc%3Cscript%3E", "only letters, digits"),
        ("PROLIFIC_PID=a%20b", "only letters, digits"),
        ("PROLIFIC_PID=a&PROLIFIC_PID=b", "more than once"),
    ):
        r = c.get(f"/s/{token}?{query}", follow_redirects=False)
        assert r.status_code == 400 and problem in r.text, (query, r.text)
        assert "<script>" not in r.text
    assert _count(url) == n
    assert c.get(f"/s/not-a-token?{QUERY}", follow_redirects=False).status_code == 404

    # closed recruitment: no new place, but those who have one keep it
    with db.session_scope(url) as s:
        s.get(Study, sid).status = "closed"
    r = c.get(f"/s/{token}?PROLIFIC_PID=late&STUDY_ID=x&SESSION_ID=y", follow_redirects=False)
    assert r.status_code == 410 and _count(url) == n
    r = c.get(f"/s/{token}?{QUERY}", follow_redirects=False)
    assert r.headers["location"] == first.headers["location"]


def _events(url: str) -> list[Event]:
    with db.session_scope(url) as s:
        out = list(s.scalars(select(Event).order_by(Event.id)))
        s.expunge_all()
        return out


def test_a_study_without_recruitment_has_no_open_link(app) -> None:
    c, url = app
    _, token, codes = _study(url, Path("tests/data/short_racing.yaml").read_text(), 1)
    assert token is None
    # a per-participant link with stray parameters works as before
    r = c.get(f"/p/{codes[0]}?PROLIFIC_PID=abc", follow_redirects=False)
    assert r.status_code == 200


def test_a_per_participant_link_keeps_the_panel_ids_once(app) -> None:
    c, url = app
    _, _, codes = _study(url, PROTOCOL.read_text(), 2)
    r = c.get(f"/p/{codes[0]}?{QUERY}&dpr=0.5", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/p/{codes[0]}?dpr=0.5"
    r = c.get(
        f"/p/{codes[0]}?PROLIFIC_PID=someoneelse&STUDY_ID=x&SESSION_ID=y", follow_redirects=False
    )
    assert r.status_code == 303  # not stored again: the first link's identifiers stay
    r = c.get(f"/p/{codes[1]}?{QUERY}", follow_redirects=False)  # that PID has a place
    assert r.status_code == 400 and "already taking part" in r.text
    r = c.get(f"/p/{codes[1]}?PROLIFIC_PID=bad%21", follow_redirects=False)
    assert r.status_code == 400
    with db.session_scope(url) as s:
        a, b = s.scalars(select(Participant).order_by(Participant.id))
        assert a.panel_pid == PID and a.panel_params["SESSION_ID"] == "sess01"
        assert b.panel_pid is None and b.panel_params is None


def test_the_end_urls_of_a_panel_participant(app) -> None:
    c, url = app
    _, token, codes = _study(url, PROTOCOL.read_text(), 1)
    code = c.get(f"/s/{token}?{QUERY}", follow_redirects=False).headers["location"][3:]
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        p.status, p.completion_code, p.current_step = "completed", "AB12CD34", 6
        plain = repo.participant_by_code(s, codes[0])  # a link without panel parameters
        plain.status, plain.completion_code, plain.current_step = "completed", "EEEE0000", 6
    state = c.get(f"/api/p/{code}").json()
    assert state["step"] == "debrief" and state["panel"] == "Prolific"
    assert state["redirect_url"] == (
        "https://app.prolific.com/submissions/complete?cc=C1TEST&code=AB12CD34"
    )
    assert state["redirect_after_s"] == 2
    assert "redirect_url" not in c.get(f"/api/p/{codes[0]}").json()
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        p.status, p.excluded = "excluded", True
    assert (
        c.get(f"/api/p/{code}").json()["redirect_url"]
        == "https://app.prolific.com/submissions/complete?cc=SCREENED"
    )


def _skip_to(url: str, code: str, step: int) -> None:
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        p.current_step, p.status = step, "active"


def test_nasa_tlx_is_six_answers_in_the_export_and_the_analysis(app, tmp_path: Path) -> None:
    c, url = app
    sid, _, codes = _study(url, PROTOCOL.read_text(), 2)
    _skip_to(url, codes[0], 5)
    state = c.get(f"/api/p/{codes[0]}").json()
    assert state["step"] == "questionnaire"
    tlx = state["items"][0]
    assert tlx["type"] == "nasa_tlx" and (tlx["min"], tlx["max"], tlx["step"]) == (0, 100, 5)
    assert [x["id"] for x in tlx["subscales"]] == [
        "tlx_mental",
        "tlx_physical",
        "tlx_temporal",
        "tlx_performance",
        "tlx_effort",
        "tlx_frustration",
    ]
    assert tlx["subscales"][3]["labels"] == ["Perfect", "Failure"]
    good = {
        "tlx_mental": 70,
        "tlx_physical": 20,
        "tlx_temporal": 55,
        "tlx_performance": 35,
        "tlx_effort": 80,
        "tlx_frustration": 0,
    }
    for change, problem in (
        ({"tlx_effort": None}, "Effort: please mark the scale"),
        ({"tlx_mental": 72}, "Mental demand: choose a value from 0 to 100"),
        ({"tlx_physical": 105}, "from 0 to 100"),
        ({"tlx_temporal": -5}, "from 0 to 100"),
        ({"tlx_frustration": True}, "from 0 to 100"),
        ({"tlx_performance": "35"}, "from 0 to 100"),
        ({"tlx": 50}, "unknown items"),
    ):
        answers = {k: v for k, v in {**good, **change}.items() if v is not None}
        r = c.post(f"/api/p/{codes[0]}/steps/questionnaire", json={"payload": {"answers": answers}})
        assert r.status_code == 422 and problem in r.json()["detail"], (change, r.json())
    with db.session_scope(url) as s:
        assert s.scalar(select(func.count()).select_from(QuestionnaireResponse)) == 0
    r = c.post(
        f"/api/p/{codes[0]}/steps/questionnaire", json={"payload": {"answers": {**good, "fun": 4}}}
    )
    assert r.status_code == 200 and r.json()["step"] == "debrief"

    out = export.export_study(url, sid, tmp_path / "export")
    answers = pd.read_csv(tmp_path / "export" / "answers.csv")
    got = dict(zip(answers["item_id"], answers["value_num"], strict=True))
    assert got == {**{k: float(v) for k, v in good.items()}, "fun": 4.0}
    assert out.counts["answers"] == 7
    wide = pd.read_csv(tmp_path / "export" / "participants_wide.csv")
    assert wide.loc[wide["code"] == codes[0], "q_tlx_effort"].item() == 80
    for source in (url, tmp_path / "export"):  # the database and the folder agree
        data = analysis.load(source, sid) if source == url else analysis.load(source)
        row = data.participants.set_index("code").loc[codes[0]]
        assert row["tlx_raw_tlx"] == pytest.approx(sum(good.values()) / 6)  # 43.33...
        assert row["tlx_performance"] == 35
        assert pd.isna(data.participants.set_index("code").loc[codes[1], "tlx_raw_tlx"])


def _with_data(url: str, code: str) -> tuple[int, int]:
    """Give the participant a completed trial with samples and an answer (as a run would)."""
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        p.status, p.current_step = "active", 5  # the questionnaire: no worker is warmed
        t = Trial(
            participant_id=p.id,
            study_id=p.study_id,
            task="racing",
            phase="baseline",
            phase_index=0,
            seq=0,
            attempt=1,
            assistance="none",
            status="completed",
            end_reason="finished",
            started_at=utcnow(),
            ended_at=utcnow(),
            metrics={"lap_time_s": 61.5, "collisions": 1},
        )
        s.add(t)
        s.flush()
        row = {c: 0.0 for c in SAMPLE_COLUMNS}
        row.update(trial_id=t.id, collision=False, candidate=None, phi_zpd=None)
        s.execute(insert(Sample), [{**row, "tick": k, "t": k / 60} for k in range(1, 121)])
        s.add(QuestionnaireResponse(participant_id=p.id, item_id="fun", value_num=3.0))
        repo.log_event(
            s,
            "system",
            "trial.completed",
            study_id=p.study_id,
            participant_id=p.id,
            trial_id=t.id,
            payload={"end_reason": "finished", "metrics": t.metrics},
        )
        return p.id, t.id


@pytest.mark.parametrize("rule", ["keep", "delete"])
def test_withdrawal_applies_the_protocol_data_rule(app, rule: str) -> None:
    c, url = app
    text = PROTOCOL.read_text().replace("withdrawal: {data: keep}", f"withdrawal: {{data: {rule}}}")
    sid, _, codes = _study(url, text, 2)
    pid, tid = _with_data(url, codes[0])
    other, other_tid = _with_data(url, codes[1])
    state = c.get(f"/api/p/{codes[0]}").json()
    assert state["withdrawal_data"] == rule
    assert c.post(f"/api/p/{codes[0]}/withdraw", json={"confirm": False}).status_code == 422
    r = c.post(f"/api/p/{codes[0]}/withdraw", json={"confirm": True})
    assert r.status_code == 200
    final = r.json()
    assert final["withdrawn"] and final["step"] == "withdrawn" and "withdrawn" in final["text"]
    again = c.post(f"/api/p/{codes[0]}/withdraw", json={"confirm": True})  # harmless
    assert again.status_code == 200 and again.json()["withdrawn"]
    # the session is over: no step, no trial; the link shows the final message
    r = c.post(f"/api/p/{codes[0]}/steps/controls", json={"payload": {}})
    assert r.status_code == 409 and r.json()["state"]["withdrawn"]
    assert c.post(f"/api/p/{codes[0]}/trial", json={}).status_code == 409
    assert c.get(f"/p/{codes[0]}").status_code == 200
    with db.session_scope(url) as s:
        p = s.get(Participant, pid)
        assert p.status == "withdrawn" and p.withdrawn_at is not None
        trials = s.scalar(select(func.count()).select_from(Trial).where(Trial.id == tid))
        samples = s.scalar(select(func.count()).select_from(Sample).where(Sample.trial_id == tid))
        answers = s.scalar(
            select(func.count())
            .select_from(QuestionnaireResponse)
            .where(QuestionnaireResponse.participant_id == pid)
        )
        withdrawn = list(s.scalars(select(Event).where(Event.action == "participant.withdrawn")))
        assert len(withdrawn) == 1 and withdrawn[0].participant_id == pid  # pseudonymous id
        assert withdrawn[0].payload["data"] == rule
        assert withdrawn[0].payload["step"] == "questionnaire"
        completed = s.scalar(
            select(Event).where(Event.action == "trial.completed", Event.participant_id == pid)
        )
        # someone else's data is untouched whatever the rule
        assert (
            s.scalar(select(func.count()).select_from(Sample).where(Sample.trial_id == other_tid))
            == 120
        )
        assert s.get(Participant, other).status == "active"
        if rule == "keep":
            assert (trials, samples, answers) == (1, 120, 1)
            assert completed.trial_id == tid and completed.payload["metrics"]["lap_time_s"] == 61.5
        else:
            assert (trials, samples, answers) == (0, 0, 0)
            assert completed is None  # their own events go too: a tombstone stays
            assert "reason" not in withdrawn[0].payload
            deleted = s.scalar(
                select(Event).where(Event.action == "participant.withdrawal_data_deleted")
            )
            counts = {k: deleted.payload[k] for k in ("trials", "samples", "decisions", "answers")}
            assert counts == {"trials": 1, "samples": 120, "decisions": 0, "answers": 1}
            assert p.system_check is None and p.panel_params is None and p.consent_at is None
    # the export: the participant is there, withdrawn, with (keep) or without (delete) data
    data = analysis.load(url, sid)
    row = data.participants.set_index("participant_id").loc[pid]
    assert row["status"] == "withdrawn" and not pd.isna(row["withdrawn_at"])
    assert (data.trials["participant_id"] == pid).sum() == (1 if rule == "keep" else 0)


def test_recruitment_sections_are_checked() -> None:
    base = Path("tests/data/short_racing.yaml").read_text()
    for section, problem in (
        ("recruitment: {panel: custom}", "a custom panel names the query parameters"),
        ("recruitment: {panel: ebay}", "panel"),
        ("recruitment: {panel: sona, id_param: nope}", "id_param 'nope' is not one of"),
        ("recruitment: {panel: prolific, params: [a, a]}", "must not repeat"),
        ("recruitment: {panel: prolific, params: ['1x']}", "params.0"),
        (
            "recruitment: {panel: prolific, completion_url: 'http://panel.example/{x}'}",
            "unknown placeholder {x}",
        ),
        ("recruitment: {panel: prolific, completion_url: 'http://panel.example/c'}", "https://"),
        (
            "recruitment: {panel: prolific, completion_url: 'javascript:alert(1)'}",
            "absolute https:// URL",
        ),
        (
            "recruitment: {panel: prolific, completion_url: 'https://p.example/{a!r}'}",
            "plain {name}",
        ),
        (
            "recruitment: {panel: prolific, return_url: 'https://p.example/{completion_code}'}",
            "unknown placeholder {completion_code}",
        ),
        ("withdrawal: {data: shred}", "withdrawal.data"),
    ):
        with pytest.raises(Exception) as exc:
            parse_protocol(base + section + "\n", "p.yaml")
        assert problem in str(exc.value), (section, str(exc.value))
    p = parse_protocol(base + "recruitment: {panel: mturk}\n", "p.yaml")
    assert p.recruitment.params == ["workerId", "assignmentId", "hitId"]
    assert p.recruitment.id_param == "workerId" and p.withdrawal.data == "keep"
    sona = parse_protocol(base + "recruitment: {panel: sona, params: [survey_code]}\n", "p.yaml")
    assert sona.recruitment.id_param == "survey_code"
    with pytest.raises(Exception, match="preview of the HIT"):
        p.recruitment.require_id(
            p.recruitment.parse(
                [("workerId", "A1"), ("assignmentId", "ASSIGNMENT_ID_NOT_AVAILABLE")]
            )
        )
    # the protocol files in the repository still load
    model, _ = load_protocol(PROTOCOL)
    assert model.recruitment.panel_name == "Prolific"
    assert model.recruitment.render(
        model.recruitment.completion_url, {"PROLIFIC_PID": "a"}, completion_code="X/&Y"
    ) == ("https://app.prolific.com/submissions/complete?cc=C1TEST&code=X%2F%26Y")


def test_the_dashboard_shows_the_open_link_and_the_panel_ids(sqlite_url: str, monkeypatch) -> None:
    from tests.integration.admin_support import make_env

    for env in make_env(sqlite_url, monkeypatch):
        sid, token, _ = _study(sqlite_url, PROTOCOL.read_text())
        r = env.anon.get(f"/s/{token}?{QUERY}", follow_redirects=False)
        code = r.headers["location"][3:]
        staff = env.client("eve")
        page = staff.get(f"/admin/studies/{sid}")
        assert page.status_code == 200 and f"/s/{token}</code>" in page.text
        assert "<code>PROLIFIC_PID</code>" in page.text
        assert staff.get(f"/api/admin/studies/{sid}").json()["open_link"]["params"] == [
            "PROLIFIC_PID",
            "STUDY_ID",
            "SESSION_ID",
        ]
        assert "Open link" not in staff.get(f"/admin/studies/{env.study_id}").text
        with db.session_scope(sqlite_url) as s:
            pid = repo.participant_by_code(s, code).id
        detail = staff.get(f"/api/admin/participants/{pid}").json()
        assert detail["panel"]["name"] == "prolific" and detail["panel"]["pid"] == PID
        assert detail["panel"]["params"]["SESSION_ID"] == "sess01"
        # the table's rows (streamed to every dashboard) do not carry them
        rows = staff.get(f"/api/admin/studies/{sid}/participants").json()
        assert PID not in json.dumps(rows)
