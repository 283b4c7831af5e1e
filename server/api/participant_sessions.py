"""The participant API of studies over days (server/study/sessions.py): the next session as
a calendar file, the reminder address (only where the protocol asks for one), and a bot's own
clock (`psnlab simulate`: a simulated participant comes back a day later in no time)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response
from pydantic import BaseModel, Field

from server.api import errors
from server.api.deps import SessionDep
from server.api.participant import ParticipantView, StoreRoute, _live, _lookup, _view
from server.config import get_settings
from server.storage import repo
from server.study import clock, engine, reminders, sessions
from server.study.schedule import aware, calendar

router = APIRouter(
    tags=["participant"], responses=errors(403, 404, 409, 410, 422, 503), route_class=StoreRoute
)
MAX_ADVANCE_S = 400 * 86400.0  # a bot's clock moves at most this far in one call


@router.get(
    "/api/p/{code}/session.ics",
    response_class=Response,
    responses={
        200: {
            "content": {"text/calendar": {"schema": {"type": "string"}}},
            "description": "An iCalendar file with the next session's start",
        }
    },
)
def session_calendar(code: str, request: Request, session: SessionDep) -> Response:
    """The next session as a calendar event (their own link in it), while it is not open yet."""
    p = _lookup(session, code)
    ctx = engine.context(session, p)
    number = sessions.gate(ctx)
    rec = sessions.record(session, p.id, number) if number else None
    opens, closes = (aware(rec.opens_at), aware(rec.closes_at)) if rec else (None, None)
    if number is None or rec is None or rec.status != "scheduled" or not opens or not closes:
        raise HTTPException(409, "there is no session to come back for")
    spec = ctx.protocol.session_specs()[number - 1]
    link = f"{get_settings().base_url()}/p/{code}"
    label = spec.label(number)
    body = calendar(
        uid=f"psnlab-{p.id}-{number}-{int(opens.timestamp())}@psnlab",
        summary=f"{ctx.protocol.name}: {label}",
        description=(
            f"{label} (session {number} of {ctx.protocol.n_sessions()}) of {ctx.protocol.name}. "
            f"It is open until {closes.strftime('%Y-%m-%d %H:%M')} UTC. "
            f"Take part with your own link: {link}"
        ),
        url=link,
        opens_at=opens,
        closes_at=closes,
        duration=sessions.expected_duration(ctx, number),
        stamp=clock.now(p),
    )
    return Response(
        body,
        media_type="text/calendar",
        headers={
            "Content-Disposition": f'attachment; filename="session-{number}.ics"',
            "Cache-Control": "no-store",
        },
    )


class AddressBody(BaseModel):
    address: str = Field(..., min_length=3, max_length=reminders.MAX_ADDRESS)


class AddressStored(BaseModel):
    stored: bool = Field(description="whether an address is kept for reminders now")


@router.post("/api/p/{code}/reminder-address", response_model=AddressStored)
def give_address(
    code: str, body: AddressBody, request: Request, session: SessionDep
) -> dict[str, Any]:
    """An e-mail address for this participant's reminders: only where the protocol asks for
    one (`reminders.ask_email`), else 404 and nothing is stored."""
    p = _lookup(session, code)
    ctx = engine.context(session, p)
    try:
        reminders.set_address(session, ctx, body.address)
    except reminders.NotAsked:
        raise HTTPException(404, "this study does not ask for an e-mail address") from None
    except reminders.BadAddress as exc:
        raise HTTPException(422, str(exc)) from None
    return {"stored": True}


@router.delete("/api/p/{code}/reminder-address", response_model=AddressStored)
def forget_address(code: str, request: Request, session: SessionDep) -> dict[str, Any]:
    """Delete this participant's reminder address (no more e-mails)."""
    p = _lookup(session, code)
    reminders.forget_address(session, p, "participant")
    return {"stored": False}


class ClockBody(BaseModel):
    advance_s: float = Field(..., ge=0, le=MAX_ADVANCE_S, description="seconds forward")


@router.post("/api/p/{code}/clock", response_model=ParticipantView)
def advance_clock(code: str, body: ClockBody, request: Request, session: SessionDep) -> Any:
    """Bots only (like a time scale): move this participant's own study clock forward, e.g.
    to a day later, and answer with their view on it (a window missed meanwhile is recorded)."""
    p = _lookup(session, code)
    live = _live(request)
    if not (p.is_bot and live.settings.allow_bot_time_scale):
        raise HTTPException(403, "only bot sessions may move their clock")
    p.clock_offset_s = float(p.clock_offset_s or 0.0) + body.advance_s
    session.flush()
    repo.log_event(
        session,
        engine.actor(p),
        "clock.advanced",
        study_id=p.study_id,
        participant_id=p.id,
        payload={"advance_s": body.advance_s, "offset_s": p.clock_offset_s},
    )
    return _view(request, session, p)
