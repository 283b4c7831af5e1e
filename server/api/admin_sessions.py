"""The experimenter's day of a study over days (server/study/reminders.py): who is due today,
overdue, missed or in a later session, per session, with a copy-ready reminder for each, and
the reminder sender (SMTP, when the settings configure one) for those who gave an address.
Times are UTC in the answers; `tz` (the dashboard sends the browser's zone) decides what
"today" is and the zone of the times in the reminder texts."""

from __future__ import annotations

import smtplib
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi import Path as FastPath
from pydantic import BaseModel, Field

from server.api import errors
from server.api.admin import RowId, _study, iso, link
from server.api.auth import Reader, Runner
from server.api.deps import SessionDep
from server.storage import db, repo
from server.study import clock, reminders

router = APIRouter(
    prefix="/api/admin", tags=["admin"], responses=errors(400, 401, 403, 404, 409, 422, 503)
)
Zone = Annotated[str, Query(max_length=64, pattern=r"^[A-Za-z0-9_+\-/]*$")]


class DueRow(BaseModel):
    participant_id: int
    code: str | None = Field(description="the link code (null for roles that run no sessions)")
    condition: str
    session: int
    session_name: str
    category: str = Field(description="due | overdue | missed | in_session | upcoming")
    opens_at: str | None
    closes_at: str | None
    started_at: str | None
    missed_at: str | None
    reminded_at: str | None
    reminders_sent: int
    address: str | None = Field(description="the reminder address, masked; null: none given")
    subject: str | None
    message: str | None = Field(description="the reminder to copy (times in the zone asked)")


class StudyDay(BaseModel):
    zone: str = Field(description="the zone of 'today' and of the reminder texts")
    now: str
    n_sessions: int
    ask_email: bool = Field(description="whether the protocol asks for reminder addresses")
    sender: bool = Field(description="whether an SMTP reminder sender is configured")
    counts: dict[str, dict[str, int]] = Field(description="per session: rows per category")
    rows: list[DueRow]


@router.get("/studies/{study_id}/sessions", response_model=StudyDay)
def study_day(study_id: RowId, staff: Reader, s: SessionDep, tz: Zone = "UTC") -> dict[str, Any]:
    """The study's later sessions today in zone `tz`: due, overdue, missed, in session and
    upcoming rows (missed windows are recorded first), each due row with its reminder. An
    analyst sees no codes, links, addresses or messages (they carry the link)."""
    st = _study(s, study_id)
    protocol = repo.study_protocol(st)
    rows, zone = reminders.day(s, study_id, tz, link)
    counts: dict[str, dict[str, int]] = {}
    for r in rows:
        c = counts.setdefault(str(r.session), dict.fromkeys(reminders.CATEGORIES, 0))
        c[r.category] += 1
    return {
        "zone": str(zone),
        "now": clock.now().isoformat(),
        "n_sessions": protocol.n_sessions(),
        "ask_email": reminders.asks(protocol),
        "sender": reminders.configured(),
        "counts": counts,
        "rows": [
            {
                **r.__dict__,
                **({} if staff.can_run else {"code": None, "address": None, "message": None}),
                "opens_at": iso(r.opens_at),
                "closes_at": iso(r.closes_at),
                "started_at": iso(r.started_at),
                "missed_at": iso(r.missed_at),
                "reminded_at": iso(r.reminded_at),
            }
            for r in rows
        ],
    }


class Sent(BaseModel):
    sent_to: str = Field(description="the address, masked")


@router.post("/studies/{study_id}/sessions/{pid}/{number}/remind", response_model=Sent)
def remind(
    study_id: RowId,
    pid: RowId,
    number: Annotated[int, FastPath(ge=2, le=20)],
    staff: Runner,
    tz: Zone = "UTC",
) -> dict[str, Any]:
    """Send this participant's reminder for session `number` now (the configured SMTP server)."""
    if not reminders.configured():
        raise HTTPException(409, "no reminder sender is configured (PSNLAB_SMTP_HOST, _FROM)")
    try:
        with db.session_scope() as s:  # the claim and its event commit only if it was sent
            _study(s, study_id)
            to = reminders.send_one(s, study_id, pid, number, link, tz)
            repo.log_event(
                s,
                f"experimenter:{staff.username}",
                "reminders.requested",
                study_id=study_id,
                participant_id=pid,
                payload={"session": number},
            )
    except LookupError as exc:
        raise HTTPException(409, str(exc)) from None
    except (smtplib.SMTPException, OSError) as exc:
        raise HTTPException(
            503, f"the SMTP server did not take the message ({exc.__class__.__name__})"
        ) from None
    return {"sent_to": to}


class SentAll(BaseModel):
    sent: int
    failed: int
    skipped: int


@router.post("/studies/{study_id}/sessions/remind-due", response_model=SentAll)
def remind_due(study_id: RowId, staff: Runner, tz: Zone = "UTC") -> dict[str, Any]:
    """Send the reminder of every open window not reminded yet (those with an address)."""
    if not reminders.configured():
        raise HTTPException(409, "no reminder sender is configured (PSNLAB_SMTP_HOST, _FROM)")
    with db.session_scope() as s:
        _study(s, study_id)
    res = reminders.send_due(db.session_scope, study_id, link, tz)
    return {"sent": res.sent, "failed": res.failed, "skipped": res.skipped}
