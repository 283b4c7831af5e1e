"""A participant's sessions on the database (`participant_sessions`; the protocol side and the
timing rules are server/study/schedule.py).

- Session 1 starts at consent (`start_first`).
- A session ends with its last trial (`after_trial`, from `engine.finish_trial`); the next one
  is then scheduled: its window opens `opens_after_h` after that end and closes `window_h`
  later, on the participant's study clock (server/study/clock.py).
- The participant's link then stands on the return step `session:K` (plan.py): before the
  window the page says when to come back (in their own zone, with a calendar file); inside it,
  "Start" begins session K (`begin`); once the window has closed the session is recorded as
  missed the first time anyone looks (`refresh`: the participant's own link, the dashboard's
  day, the reminder sender, a bot's clock moving) and the protocol's `if_missed` applies: `end`
  (status `missed`: the link shows that the window was missed, nothing more) or `continue`
  (on to the next session, scheduled from the missed window's close).
- A panel participant's return through the panel's link (a Prolific follow-up study, SONA's
  next part) keeps that link's parameters for the session (`note_panel_visit`), and the end of
  each session has its own completion code and, with `sessions[k].completion_url`, its own
  completion redirect (`panel_urls`).

Every change is an audit event: `session.started`, `session.completed`, `session.scheduled`,
`session.missed`."""

from __future__ import annotations

import datetime as dt
import secrets
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.storage import repo
from server.storage.models import Participant, ParticipantSession, Study
from server.study import clock, plan
from server.study.protocol import Protocol as StudyProtocol
from server.study.protocol import SessionSpec
from server.study.recruitment import panel_ids
from server.study.schedule import aware, state, window

# A session's completion redirect (panel) follows at once only this soon after its end; later
# visits (checking the return time) show the link instead of sending them away again.
REDIRECT_WITHIN = dt.timedelta(minutes=15)
ENDED = ("withdrawn", "excluded", "missed", "completed")


class NotOpen(Exception):
    """The return step was asked for outside its window."""


class Context(Protocol):
    """Where a participant is (engine.Context has these; this module cannot import the
    engine, which calls it)."""

    participant: Participant
    study: Study
    protocol: StudyProtocol

    @property
    def steps(self) -> list[str]: ...

    @property
    def step(self) -> str: ...


@dataclass
class _Where:
    participant: Participant
    study: Study
    protocol: StudyProtocol

    @property
    def steps(self) -> list[str]:
        return plan.steps(self.protocol)

    @property
    def step(self) -> str:
        s = self.steps
        return s[min(self.participant.current_step, len(s) - 1)]


def where(session: Session, p: Participant) -> Context:
    study = session.get_one(Study, p.study_id)
    return _Where(p, study, repo.study_protocol(study))


def _event(
    session: Session, ctx: Context, action: str, payload: dict[str, Any], at: dt.datetime
) -> None:
    repo.log_event(
        session,
        f"participant:{ctx.participant.id}",
        action,
        study_id=ctx.study.id,
        participant_id=ctx.participant.id,
        payload=payload,
        at=at,
    )


def records(session: Session, participant_id: int) -> list[ParticipantSession]:
    return list(
        session.scalars(
            select(ParticipantSession)
            .where(ParticipantSession.participant_id == participant_id)
            .order_by(ParticipantSession.number)
        )
    )


def record(session: Session, participant_id: int, number: int) -> ParticipantSession | None:
    return session.scalar(
        select(ParticipantSession).where(
            ParticipantSession.participant_id == participant_id,
            ParticipantSession.number == number,
        )
    )


def _new(session: Session, ctx: Context, number: int, **values: Any) -> ParticipantSession:
    rec = ParticipantSession(
        participant_id=ctx.participant.id, study_id=ctx.study.id, number=number, **values
    )
    session.add(rec)
    session.flush()
    return rec


def gate(ctx: Context) -> int | None:
    """The session whose return step the participant stands on, or None."""
    step = ctx.step
    return int(step[len(plan.SESSION_STEP) :]) if step.startswith(plan.SESSION_STEP) else None


def current(ctx: Context) -> int:
    """The session (from 1) of the participant's current step."""
    return plan.session_of_step(ctx.protocol, ctx.participant.current_step)


def start_first(session: Session, ctx: Context, now: dt.datetime) -> None:
    """Consent: session 1 begins."""
    if record(session, ctx.participant.id, 1) is None:
        _new(session, ctx, 1, status="started", started_at=now)


def after_trial(session: Session, ctx: Context, number: int, ended_at: dt.datetime) -> None:
    """A completed trial of session `number` moved the participant on: if it was the
    session's last, the session has ended and the next one is scheduled."""
    if ctx.step.startswith("trial:") and current(ctx) == number:
        return  # more trials of this session
    p = ctx.participant
    rec = record(session, p.id, number) or _new(
        session, ctx, number, status="started", started_at=ended_at
    )
    if rec.status == "completed":
        return
    last = number == ctx.protocol.n_sessions()
    rec.status, rec.ended_at = "completed", ended_at
    if not last:  # the last session's code is the study's, given at the debrief (`finished`)
        rec.completion_code = rec.completion_code or secrets.token_hex(4).upper()
    _event(session, ctx, "session.completed", {"session": number}, ended_at)
    if not last:
        _schedule(session, ctx, number + 1, ended_at)


def finished(session: Session, ctx: Context) -> None:
    """The debrief: the last session's completion code is the participant's (the study's)."""
    p = ctx.participant
    rec = record(session, p.id, ctx.protocol.n_sessions())
    if rec is not None and p.completion_code and not rec.completion_code:
        rec.completion_code = p.completion_code


def _schedule(session: Session, ctx: Context, number: int, after: dt.datetime) -> None:
    spec = ctx.protocol.session_specs()[number - 1]
    opens, closes = window(spec, after)
    rec = record(session, ctx.participant.id, number)
    if rec is None:
        rec = _new(session, ctx, number, status="scheduled", opens_at=opens, closes_at=closes)
    else:
        rec.status, rec.opens_at, rec.closes_at = "scheduled", opens, closes
    _event(
        session,
        ctx,
        "session.scheduled",
        {"session": number, "opens_at": opens.isoformat(), "closes_at": closes.isoformat()},
        after,
    )


def _gate_record(session: Session, ctx: Context, number: int) -> ParticipantSession:
    """The return step's record; made now if the participant got here some other way (the
    experimenter moved them, or their data predate sessions)."""
    rec = record(session, ctx.participant.id, number)
    if rec is None:
        prev = record(session, ctx.participant.id, number - 1)
        after = aware(prev.ended_at if prev is not None else None) or clock.now(ctx.participant)
        _schedule(session, ctx, number, after)
        rec = record(session, ctx.participant.id, number)
        assert rec is not None
    return rec


def refresh(session: Session, ctx: Context, now: dt.datetime | None = None) -> None:
    """Record a missed window once it has closed (the first time anyone looks)."""
    number = gate(ctx)
    p = ctx.participant
    if number is None or p.status in ENDED:
        return
    now = now or clock.now(p)
    rec = _gate_record(session, ctx, number)
    closes = aware(rec.closes_at)
    if rec.status == "scheduled" and closes is not None and now >= closes:
        _missed(session, ctx, rec, closes)


def _missed(session: Session, ctx: Context, rec: ParticipantSession, closes: dt.datetime) -> None:
    p, spec = ctx.participant, ctx.protocol.session_specs()[rec.number - 1]
    rec.status, rec.missed_at = "missed", closes
    _event(session, ctx, "session.missed", {"session": rec.number, "rule": spec.if_missed}, closes)
    if spec.if_missed == "end":
        p.status, p.finished_at = "missed", closes
        repo.touch(p)
        return
    # continue: on to the next session (from the missed window's close), or to the end
    names = ctx.steps
    nxt = f"{plan.SESSION_STEP}{rec.number + 1}"
    if nxt in names:
        p.current_step = names.index(nxt)
        _schedule(session, ctx, rec.number + 1, closes)
    else:
        p.current_step = next(
            i for i, n in enumerate(names) if n in plan.POST_STEPS and i > p.current_step
        )
        if ctx.step == "debrief":
            p.status, p.finished_at = "completed", closes
            p.completion_code = p.completion_code or secrets.token_hex(4).upper()
            finished(session, ctx)
    repo.touch(p)


def begin(session: Session, ctx: Context, now: dt.datetime) -> int:
    """The participant starts the session of their return step: only inside its window.
    Raises NotOpen otherwise (refresh has recorded a missed window by then). Returns the
    session's number."""
    number = gate(ctx)
    assert number is not None
    refresh(session, ctx, now)
    rec = _gate_record(session, ctx, number)
    opens, closes = aware(rec.opens_at), aware(rec.closes_at)
    if rec.status != "scheduled" or opens is None or closes is None:
        raise NotOpen(rec.status)
    if state(opens, closes, now) != "open":
        raise NotOpen(state(opens, closes, now))
    rec.status, rec.started_at = "started", now
    prev = record(session, ctx.participant.id, number - 1)
    ended = aware(prev.ended_at) if prev is not None else None
    delay = None if ended is None else round((now - ended).total_seconds() / 3600.0, 3)
    _event(session, ctx, "session.started", {"session": number, "delay_h": delay}, now)
    return number


def note_panel_visit(session: Session, p: Participant, ids: dict[str, str]) -> None:
    """A return through the panel's link: keep its parameters for the session it is for (the
    one the participant is due for or in). Values are stored, never logged."""
    if not ids:
        return
    ctx = where(session, p)
    if ctx.protocol.n_sessions() < 2:
        return
    number = gate(ctx) or current(ctx)
    rec = record(session, p.id, number)
    if rec is not None and rec.status in ("scheduled", "started") and rec.panel_params != ids:
        rec.panel_params = dict(ids)


def _iso(t: dt.datetime | None) -> str | None:
    t = aware(t)
    return None if t is None else t.isoformat()


def expected_duration(ctx: Context, number: int) -> dt.timedelta:
    """How long a session's sitting takes, about: its trials at their time limit plus a
    minute each for the steps between them, at least 10 minutes."""
    n = plan.session_trials(ctx.protocol)[number - 1]
    t = ctx.protocol.trial
    return dt.timedelta(seconds=max(600.0, n * (t.time_limit_s + t.countdown_s + 60.0)))


def view(session: Session, ctx: Context, code: str) -> dict[str, Any]:
    """What the participant page shows of the sessions: on every step of a protocol with
    sessions, which one they are in; on a return step, its window and state."""
    n = ctx.protocol.n_sessions()
    if n < 2:
        return {}
    specs = ctx.protocol.session_specs()
    p = ctx.participant
    number = gate(ctx) or current(ctx)
    out: dict[str, Any] = {
        "session": {"number": number, "of": n, "name": specs[number - 1].label(number)}
    }
    if gate(ctx) is None:
        return out
    now = clock.now(p)
    rec = _gate_record(session, ctx, number)
    opens, closes = aware(rec.opens_at), aware(rec.closes_at)
    assert opens is not None and closes is not None
    st = "missed" if rec.status == "missed" else state(opens, closes, now)
    prev = record(session, p.id, number - 1)
    info = out["session"]
    info.update(
        {
            "state": st,
            "opens_at": opens.isoformat(),
            "closes_at": closes.isoformat(),
            "now": now.isoformat(),
            "opens_in_s": round((opens - now).total_seconds(), 1),
            "closes_in_s": round((closes - now).total_seconds(), 1),
            "text": specs[number - 1].text,
            "calendar_url": f"/api/p/{code}/session.ics" if st == "waiting" else None,
            "if_missed": specs[number - 1].if_missed,
            "previous": None
            if prev is None
            else {
                "number": prev.number,
                "name": specs[prev.number - 1].label(prev.number),
                "status": prev.status,
                "ended_at": _iso(prev.ended_at),
                "completion_code": prev.completion_code,
            },
        }
    )
    return out


def panel_urls(session: Session, ctx: Context) -> dict[str, Any]:
    """Per-session completion redirects of a panel participant (recruitment panels):
    the end of session K (K < last) goes to `sessions[K].completion_url` with that session's
    code and the parameters they came back with; the study's end goes to the last session's
    URL, or to `recruitment.completion_url` filled in with the last session's parameters.
    Empty without a panel or sessions."""
    rec_cfg = ctx.protocol.recruitment
    p = ctx.participant
    if rec_cfg is None or ctx.protocol.n_sessions() < 2 or not panel_ids(p):
        return {}
    specs = ctx.protocol.session_specs()
    number = gate(ctx)
    if number is not None and p.status not in ENDED:
        prev = record(session, p.id, number - 1)
        spec = specs[number - 2]
        if prev is None or prev.status != "completed" or not spec.completion_url:
            return {}
        ids = {**panel_ids(p), **(prev.panel_params or {})}
        url = rec_cfg.render(spec.completion_url, ids, completion_code=prev.completion_code)
        ended = aware(prev.ended_at)
        soon = ended is not None and clock.now(p) - ended < REDIRECT_WITHIN
        out: dict[str, Any] = {"session_completion_url": url}
        if soon and url:
            out["redirect_url"] = url
        return out
    if p.status == "completed" and ctx.step == "debrief":
        last = record(session, p.id, len(specs))
        ids = {**panel_ids(p), **((last.panel_params if last else None) or {})}
        template = specs[-1].completion_url or rec_cfg.completion_url
        url = rec_cfg.render(template, ids, completion_code=p.completion_code)
        return {"redirect_url": url} if url else {}
    return {}


def return_url(session: Session, ctx: Context) -> dict[str, Any]:
    """A withdrawn panel participant's "Return to the panel" link of the session they
    withdrew in, where that session has its own `return_url` (else the recruitment's stays)."""
    rec_cfg = ctx.protocol.recruitment
    p = ctx.participant
    if rec_cfg is None or ctx.protocol.n_sessions() < 2 or not panel_ids(p):
        return {}
    number = gate(ctx) or current(ctx)
    template = ctx.protocol.session_specs()[number - 1].return_url
    if not template:
        return {}
    rec = record(session, p.id, number)
    ids = {**panel_ids(p), **((rec.panel_params if rec else None) or {})}
    url = rec_cfg.render(template, ids)
    return {"return_url": url} if url else {}


def sweep(session: Session, study_id: int) -> int:
    """Record every missed window of the study whose close has passed (each participant on
    their own clock); returns how many were recorded."""
    rows = session.scalars(
        select(ParticipantSession).where(
            ParticipantSession.study_id == study_id,
            ParticipantSession.status == "scheduled",
            ParticipantSession.closes_at.is_not(None),
        )
    ).all()
    n = 0
    for rec in rows:
        p = session.get_one(Participant, rec.participant_id)
        closes = aware(rec.closes_at)
        if p.status in ENDED or closes is None or clock.now(p) < closes:
            continue
        ctx = where(session, p)
        if gate(ctx) == rec.number:
            _missed(session, ctx, rec, closes)
            n += 1
    return n


def spec_of(ctx: Context, number: int) -> SessionSpec:
    return ctx.protocol.session_specs()[number - 1]
