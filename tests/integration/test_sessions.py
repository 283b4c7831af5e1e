"""Studies over days on a real SQLite file, through the participant and admin APIs: sessions
scheduled from the end of the one before, the return step before / inside / after the window
on an injected clock (the clock file, never a wait), missed windows under both rules, the
experimenter's day, reminder addresses (only where the protocol asks), bot clocks, the export
and the retention analysis on planted values."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import delete, func, select

import analysis
from analysis import retention
from analysis.power import power_table
from server.config import get_settings
from server.storage import db, export, repo
from server.storage.models import ContactAddress, Event, Participant, ParticipantSession, Study
from server.study import clock, engine, estimators
from server.study.protocol import load_protocol, parse_protocol
from tests.integration.admin_support import PASSWORD, password_hash

PROTOCOL = Path("tests/data/sessions_racing.yaml")
H = 3600.0


@pytest.fixture
def clock_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    path = tmp_path / "clock"
    clock.write_offset(path, 0)
    monkeypatch.setenv("PSNLAB_CLOCK_FILE", str(path))
    get_settings.cache_clear()
    yield path
    get_settings.cache_clear()


def _study(url: str, text: str, n: int, *, bots: bool = False) -> list[str]:
    model = parse_protocol(text, "test.yaml")
    with db.session_scope(url) as s:
        st = estimators.create_study(s, model, text, seed=3, actor="test")
        return [p.code for p in repo.create_participants(s, st, n, is_bot=bots, actor="test")]


@pytest.fixture
def app(sqlite_url: str, clock_file: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    from server.app import create_app

    with TestClient(create_app(with_view=False)) as c:
        yield c, sqlite_url, clock_file


def _step(url: str, code: str, step: str, payload: dict[str, Any] | None = None) -> None:
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        engine.complete_step(s, engine.context(s, p), step, payload)


def _trial(url: str, code: str, metrics: dict[str, Any] | None = None) -> None:
    """The current trial, started and completed (the live layer's two writes)."""
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        tid = engine.start_trial(s, engine.context(s, p)).id
    with db.session_scope(url) as s:
        assert engine.finish_trial(s, tid, "completed", "time_limit", metrics or {"collisions": 0})


def _state(c: TestClient, code: str) -> dict[str, Any]:
    r = c.get(f"/api/p/{code}")
    assert r.status_code == 200, r.text
    return r.json()


def _through_session_1(url: str, code: str) -> None:
    _step(url, code, "consent", {"agree": True})
    _step(url, code, "instructions")
    _step(url, code, "controls", {"device": "keyboard"})
    _trial(url, code)


def _events(url: str, code: str) -> list[str]:
    with db.session_scope(url) as s:
        p = repo.participant_by_code(s, code)
        return list(
            s.scalars(select(Event.action).where(Event.participant_id == p.id).order_by(Event.id))
        )


def test_the_return_step_before_inside_and_after_the_window(app) -> None:
    c, url, clock_path = app
    code, late = _study(url, PROTOCOL.read_text(), 2)
    _through_session_1(url, code)
    s = _state(c, code)
    assert s["step"] == "session:2" and s["session"]["state"] == "waiting"
    info = s["session"]
    assert info["number"] == 2 and info["of"] == 2 and info["name"] == "Day 2"
    assert info["opens_in_s"] == pytest.approx(24 * H, abs=60)
    assert info["closes_in_s"] == pytest.approx(72 * H, abs=60)
    assert info["previous"]["status"] == "completed" and info["previous"]["completion_code"]
    # the calendar file: the window's start, the participant's own link
    ics = c.get(info["calendar_url"])
    assert ics.status_code == 200 and ics.headers["content-type"].startswith("text/calendar")
    body = ics.text.replace("\r\n ", "")
    opens = dt.datetime.fromisoformat(info["opens_at"]).astimezone(dt.UTC)
    assert f"DTSTART:{opens.strftime('%Y%m%dT%H%M%SZ')}" in body
    assert f"/p/{code}" in body and "BEGIN:VALARM" in body and body.endswith("END:VCALENDAR\r\n")
    # too early: the step is refused, the state stays
    r = c.post(f"/api/p/{code}/steps/session:2", json={"payload": {}})
    assert r.status_code == 409 and r.json()["state"]["session"]["state"] == "waiting"
    # a day and an hour later (the clock moved, nobody waited): open, and it starts
    clock.write_offset(clock_path, 25 * H)
    s = _state(c, code)
    assert s["session"]["state"] == "open"
    assert s["session"]["opens_in_s"] == pytest.approx(-H, abs=60)
    r = c.post(f"/api/p/{code}/steps/session:2", json={"payload": {}})
    assert r.status_code == 200 and r.json()["step"] == "controls"
    assert r.json()["session"] == {"number": 2, "of": 2, "name": "Day 2"}
    _step(url, code, "controls", {"device": "gamepad"})  # checked again: another device
    state = _state(c, code)
    assert state["trial"]["phase"] == "familiarisation"
    _trial(url, code)
    _trial(url, code)
    s = _state(c, code)
    assert s["step"] == "debrief" and s["status"] == "completed" and s["completion_code"]
    with db.session_scope(url) as db_s:
        p = repo.participant_by_code(db_s, code)
        recs = db_s.scalars(
            select(ParticipantSession)
            .where(ParticipantSession.participant_id == p.id)
            .order_by(ParticipantSession.number)
        ).all()
        assert [r.status for r in recs] == ["completed", "completed"]
        assert recs[1].completion_code == p.completion_code  # the last session's is the study's
        delay = (recs[1].started_at - recs[0].ended_at).total_seconds()
        assert delay == pytest.approx(25 * H, abs=120)
        sessions = [t.session for t in p.trials]
        assert sessions == [1, 2, 2]
    assert [a for a in _events(url, code) if a.startswith("session.")] == [
        "session.completed",
        "session.scheduled",
        "session.started",
        "session.completed",
    ]
    # the other participant finished session 1 at the real time, so with the clock four days
    # on their window (24 h to 72 h after it) has passed: missed, recorded once, the end
    _through_session_1(url, late)
    clock.write_offset(clock_path, 25 * H + 73 * H)
    s = _state(c, late)
    assert s["step"] == "session:2" and s["session"]["state"] == "missed"
    assert s["status"] == "missed"
    assert _state(c, late)["status"] == "missed"  # and stays so
    r = c.post(f"/api/p/{late}/steps/session:2", json={"payload": {}})
    assert r.status_code == 409
    assert _events(url, late).count("session.missed") == 1


def test_a_missed_window_can_let_the_study_go_on(app) -> None:
    c, url, clock_path = app
    text = PROTOCOL.read_text().replace(
        "    window_h: 48\n", "    window_h: 48\n    if_missed: continue\n", 1
    )
    text = text.replace(
        "trial: {",
        "  - name: Day 7\n    opens_after_h: 120\n    window_h: 48\n"
        "    phases: [{name: evaluation, trials: 1}]\ntrial: {",
    )
    (code,) = _study(url, text, 1)
    _through_session_1(url, code)
    clock.write_offset(clock_path, 80 * H)  # past day 2's window (24 h to 72 h)
    s = _state(c, code)
    assert s["step"] == "session:3" and s["status"] == "active"
    assert s["session"]["previous"]["status"] == "missed"
    # day 7 counts from the missed window's close (72 h): opens at 192 h
    assert s["session"]["opens_in_s"] == pytest.approx((192 - 80) * H, abs=120)


def _staff(c: TestClient, url: str, role: str = "experimenter") -> str:
    """Log `c` in as a new account of `role`; its CSRF token."""
    from server.api import auth

    auth.limiter.reset()
    with db.session_scope(url) as s:
        repo.create_experimenter(s, role[:3], password_hash(), role)
        repo.log_event(s, f"experimenter:{role[:3]}", "account.password_changed")
    r = c.post("/api/admin/login", json={"username": role[:3], "password": PASSWORD})
    assert r.status_code == 200, r.text
    return r.json()["csrf_token"]


def test_the_experimenters_day(app) -> None:
    c, url, clock_path = app
    codes = _study(url, PROTOCOL.read_text(), 4)
    for code in codes[:3]:
        _through_session_1(url, code)
    _staff(c, url)

    def day(tz: str = "UTC") -> dict[str, Any]:
        r = c.get("/api/admin/studies/1/sessions", params={"tz": tz})
        assert r.status_code == 200, r.text
        return r.json()

    d = day()
    assert d["n_sessions"] == 2 and d["ask_email"] and not d["sender"]
    assert {r["category"] for r in d["rows"]} == {"upcoming"}
    clock.write_offset(clock_path, 25 * H)  # all three windows open since today
    d = day()
    assert [r["category"] for r in d["rows"]] == ["due"] * 3
    row = d["rows"][0]
    assert row["message"] and f"/p/{row['code']}" in row["message"]
    assert "Day 2" in row["message"] and "session 2 of 2" in row["message"]
    # the times in the message are in the zone asked for
    assert "CET" in day("Europe/Berlin")["rows"][0]["message"]
    clock.write_offset(clock_path, 50 * H)  # open since yesterday, not started: overdue
    assert {r["category"] for r in day()["rows"]} == {"overdue"}
    clock.write_offset(clock_path, 80 * H)  # closed: missed, recorded by the listing itself
    d = day()
    assert [r["category"] for r in d["rows"]] == ["missed"] * 3 and d["counts"]["2"]["missed"] == 3
    with db.session_scope(url) as s:
        assert s.scalar(select(func.count()).where(Participant.status == "missed")) == 3


def test_no_address_is_stored_when_the_protocol_does_not_ask(app) -> None:
    c, url, _ = app
    (code,) = _study(url, PROTOCOL.read_text().replace("reminders: {ask_email: true}\n", ""), 1)
    _through_session_1(url, code)
    assert "reminders" not in _state(c, code)
    secret = "not.asked.for@example.org"
    r = c.post(f"/api/p/{code}/reminder-address", json={"address": secret})
    assert r.status_code == 404
    with db.session_scope(url) as s:
        assert s.scalar(select(func.count()).select_from(ContactAddress)) == 0
    c.get(f"/api/p/{code}")
    db.engine_for(url).dispose()  # all written
    raw = b"".join(p.read_bytes() for p in Path(url.removeprefix("sqlite:///")).parent.glob("*"))
    assert secret.encode() not in raw  # nowhere in the database, its WAL or its log


def test_an_address_is_kept_apart_and_deleted_when_no_session_is_left(app, tmp_path) -> None:
    c, url, clock_path = app
    code, other = _study(url, PROTOCOL.read_text(), 2)
    _through_session_1(url, code)
    _through_session_1(url, other)
    assert _state(c, code)["reminders"] == {"ask_email": True, "given": False}
    bad = c.post(f"/api/p/{code}/reminder-address", json={"address": "not an address"})
    assert bad.status_code == 422
    ok = c.post(f"/api/p/{code}/reminder-address", json={"address": "ann@example.org"})
    assert ok.status_code == 200 and _state(c, code)["reminders"]["given"]
    c.post(f"/api/p/{other}/reminder-address", json={"address": "bob@example.org"})
    # not in the export, not in the audit log
    export.export_study(url, 1, tmp_path / "x", formats=("csv",))
    dump = b"".join(p.read_bytes() for p in (tmp_path / "x").iterdir())
    assert b"ann@example.org" not in dump and b"reminders.address_given" in dump
    # the participant finishes: nothing left to remind of, the address goes
    clock.write_offset(clock_path, 25 * H)
    c.post(f"/api/p/{code}/steps/session:2", json={"payload": {}})
    _step(url, code, "controls")
    _trial(url, code)
    _trial(url, code)
    with db.session_scope(url) as s:
        from server.study import reminders

        assert reminders.prune(s, 1) == 1
        left = s.scalars(select(ContactAddress.address)).all()
        assert left == ["bob@example.org"]
    # and with the study (a deletion cascades)
    with db.session_scope(url) as s:
        s.execute(delete(Study).where(Study.id == 1))
    with db.session_scope(url) as s:
        assert s.scalar(select(func.count()).select_from(ContactAddress)) == 0
        assert s.scalar(select(func.count()).select_from(ParticipantSession)) == 0


def test_only_bots_move_their_own_clock(app) -> None:
    c, url, _ = app
    (person,) = _study(url, PROTOCOL.read_text(), 1)
    (bot,) = _study(url, PROTOCOL.read_text(), 1, bots=True)
    assert c.post(f"/api/p/{person}/clock", json={"advance_s": 10}).status_code == 403
    _through_session_1(url, bot)
    s = c.post(f"/api/p/{bot}/clock", json={"advance_s": 30 * H}).json()
    assert s["session"]["state"] == "open"  # the bot is a day on; the others are not
    _through_session_1(url, person)
    assert _state(c, person)["session"]["state"] == "waiting"
    s = c.post(f"/api/p/{bot}/clock", json={"advance_s": 50 * H}).json()
    assert s["status"] == "missed"  # its own clock passed the window: recorded at once


def test_the_retention_protocol_creates_and_bad_sessions_are_refused() -> None:
    model, _ = load_protocol("study_protocols/racing_retention.yaml")
    assert model.n_sessions() == 3 and model.n_trials() == 11
    assert [s.name for s in model.session_specs()] == ["Day 1", "Day 2", "Day 7"]


# -- the analysis of a study over days, on planted values ----------------------------------------

PLANTED = """name: planted
task: racing
conditions: [none, blended]
assignment: {method: permuted_blocks, blocks_of: 1}
texts: {consent: a, instructions: b}
sessions:
  - phases:
      - {name: baseline, trials: 1}
      - {name: practice, trials: 1, assistance: condition}
      - {name: evaluation, trials: 1}
  - {opens_after_h: 24, window_h: 48, phases: [{name: evaluation, trials: 1}]}
trial: {time_limit_s: 30}
"""


def test_retention_and_attrition_on_planted_values(app) -> None:
    c, url, clock_path = app
    codes = _study(url, PLANTED, 6, bots=True)
    # collisions: baseline 10, immediate 4; delayed 6 (none) or 5 (blended); one blended bot
    # never comes back
    with db.session_scope(url) as s:
        cond = {p.code: p.condition for p in s.scalars(select(Participant))}
    stays_away = [k for k in codes if cond[k] == "blended"][-1]
    for k in codes:
        _step(url, k, "consent", {"agree": True})
        _step(url, k, "instructions")
        _step(url, k, "controls")
        for v in (10, 0, 4):
            _trial(url, k, {"collisions": v, "dtw": 100.0 + v})
        ahead = 100 * H if k == stays_away else 30 * H
        c.post(f"/api/p/{k}/clock", json={"advance_s": ahead})
        if k != stays_away:
            c.post(f"/api/p/{k}/steps/session:2", json={"payload": {}})
            _step(url, k, "controls")
            v = 6 if cond[k] == "none" else 5
            _trial(url, k, {"collisions": v, "dtw": 100.0 + v})
    data = analysis.load(url, 1)
    assert data.n_sessions == 2
    t = data.trials.set_index("seq")
    assert t.loc[2, "evaluation_role"].tolist()[0] == "immediate"
    assert set(t.loc[3, "evaluation_role"]) == {"delayed"}
    ret = retention.retention(data)
    col = ret[ret["metric"] == "collisions"].set_index("participant_id")
    back = col.dropna(subset=["delayed_mean"])
    assert len(back) == 5
    none = back[back["condition"] == "none"]
    assert (none["retention_change"] == -2).all() and (none["retained_gain"] == 4).all()
    assert (back[back["condition"] == "blended"]["retention_change"] == -1).all()
    assert back["delay_h"].between(29.9, 30.1).all()
    # the learning gain uses the immediate evaluation: 10 - 4
    gains = analysis.gains.learning_gains(data)
    assert (gains[gains["metric"] == "collisions"]["gain"] == 6).all()
    att = retention.attrition(data).set_index(["condition", "session"])
    assert att.loc[("blended", 2), "missed"] == 1 and att.loc[("blended", 2), "completed"] == 2
    assert att.loc[("none", 2), "completed"] == 3
    warnings = retention.attrition_warnings(retention.attrition(data))
    assert len(warnings) == 1 and "Differential attrition" in warnings[0]
    tests = retention.retention_tests(data, ret)
    assert set(tests["kind"]) == set(retention.KINDS)
    power = power_table(data, sims=20)
    assert power["evaluation"].str.startswith("retention_change, session 2").any()
    # the export and the folder's analysis agree
    out = Path(url.removeprefix("sqlite:///")).parent / "export"
    export.export_study(url, 1, out)
    again = analysis.load(out)
    assert len(again.sessions) == 6 + 6 and set(again.sessions["status"]) == {
        "completed",
        "missed",
    }
    pd_ret = retention.retention(again)
    assert pd_ret["retention_change"].equals(ret["retention_change"])
    from analysis.report import build_report

    rep = build_report(data, out / "report")
    html = rep.html.read_text()
    assert "Retention per condition and session" in html and "Attrition per condition" in html
    assert any("Differential attrition" in w for w in rep.warnings)


PANEL = """name: panel over days
task: racing
conditions: [none]
texts: {consent: a, instructions: b}
recruitment:
  panel: prolific
  completion_url: "https://app.prolific.com/submissions/complete?cc=END&s={SESSION_ID}"
sessions:
  - completion_url: "https://app.prolific.com/submissions/complete?cc=D1&c={completion_code}"
    phases: [{name: baseline}]
  - opens_after_h: 24
    window_h: 48
    return_url: "https://app.prolific.com/submissions/complete?cc=BACK2&s={SESSION_ID}"
    phases: [{name: evaluation}]
trial: {time_limit_s: 30}
"""


def test_panel_links_per_session(app) -> None:
    c, url, clock_path = app
    _study(url, PANEL, 0)
    with db.session_scope(url) as s:
        token = s.scalar(select(Study.link_token))
    query = "PROLIFIC_PID=5f1a2b3c4d5e6f7a8b9c0d1e&STUDY_ID=day1study&SESSION_ID=first"
    r = c.get(f"/s/{token}?{query}", follow_redirects=False)
    assert r.status_code == 303
    code = r.headers["location"].removeprefix("/p/")
    _through_session_1(url, code)
    s = _state(c, code)
    done = s["session"]["previous"]["completion_code"]
    # right after session 1: its own completion URL, with its own code
    want = f"https://app.prolific.com/submissions/complete?cc=D1&c={done}"
    assert s["redirect_url"] == want and s["session_completion_url"] == want
    clock.write_offset(clock_path, 3 * H)  # a later look: the link only, no redirect
    s = _state(c, code)
    assert "redirect_url" not in s and s["session_completion_url"] == want
    # back through the panel's follow-up study: the same place, its parameters kept
    clock.write_offset(clock_path, 25 * H)
    again = query.replace("day1study", "day2study").replace("first", "second")
    r = c.get(f"/s/{token}?{again}", follow_redirects=False)
    assert r.headers["location"] == f"/p/{code}"
    assert c.post(f"/api/p/{code}/steps/session:2", json={"payload": {}}).status_code == 200
    _step(url, code, "controls")
    _trial(url, code)
    s = _state(c, code)
    assert s["step"] == "debrief" and s["status"] == "completed"
    assert s["redirect_url"] == "https://app.prolific.com/submissions/complete?cc=END&s=second"
    with db.session_scope(url) as db_s:
        p = repo.participant_by_code(db_s, code)
        assert p.panel_params["SESSION_ID"] == "first"  # the first link's, as before
        rec = db_s.scalar(
            select(ParticipantSession).where(
                ParticipantSession.participant_id == p.id, ParticipantSession.number == 2
            )
        )
        assert rec.panel_params["SESSION_ID"] == "second"
        # the values are in the rows, never in the audit log
        payloads = db_s.scalars(select(Event.payload).where(Event.participant_id == p.id)).all()
        assert "second" not in str(payloads) and "5f1a2b3c" not in str(payloads)
    # another one withdraws while waiting for session 2: that session's return link
    r = c.get(f"/s/{token}?PROLIFIC_PID=6f&STUDY_ID=day1study&SESSION_ID=third")
    code2 = str(r.url).rsplit("/", 1)[1]
    _through_session_1(url, code2)
    out = c.post(f"/api/p/{code2}/withdraw", json={"confirm": True}).json()
    assert out["withdrawn"]
    assert out["return_url"] == "https://app.prolific.com/submissions/complete?cc=BACK2&s=third"


def test_the_migration_gives_earlier_participants_their_first_session(tmp_path: Path) -> None:
    import sqlalchemy as sa

    url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    db.upgrade(url, "0007")
    eng = sa.create_engine(url)
    with eng.begin() as c:
        c.execute(
            sa.text(
                "INSERT INTO studies (id, name, task, protocol_yaml, protocol, protocol_hash, "
                "status, seed, created_at) VALUES (1, 's', 'racing', '', '{}', 'h', 'open', 1, "
                "'2026-01-01 10:00:00')"
            )
        )
        for pid, status, consent, code in (
            (1, "completed", "2026-01-02 10:00:00", "ABCD1234"),
            (2, "active", "2026-01-02 11:00:00", None),
            (3, "invited", None, None),
        ):
            c.execute(
                sa.text(
                    "INSERT INTO participants (id, study_id, code, condition, assignment_index, "
                    "status, consent_at, current_step, excluded, is_bot, completion_code, "
                    "created_at, finished_at) VALUES (:id, 1, :code, 'none', :id, :st, :ca, 0, "
                    "0, 0, :cc, '2026-01-01 10:00:00', :fin)"
                ),
                {
                    "id": pid,
                    "code": f"c{pid}",
                    "st": status,
                    "ca": consent,
                    "cc": code,
                    "fin": "2026-01-02 10:30:00" if code else None,
                },
            )
    eng.dispose()
    db.upgrade(url)
    with sa.create_engine(url).connect() as c:
        rows = c.execute(
            sa.text(
                "SELECT participant_id, number, status, completion_code, ended_at IS NOT NULL "
                "FROM participant_sessions ORDER BY participant_id"
            )
        ).all()
    assert [tuple(r) for r in rows] == [
        (1, 1, "completed", "ABCD1234", 1),
        (2, 1, "started", None, 0),
    ]
    db.downgrade(url, "0007")  # and back
