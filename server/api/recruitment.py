"""How panel participants arrive and how anyone leaves: a study's open link /s/{token}
(server/study/panel.py) and the participant's withdrawal (server/study/withdrawal.py)."""

from __future__ import annotations

import html
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from pydantic import BaseModel, Field

from server.api import errors
from server.api.deps import SessionDep
from server.api.limits import retry_after
from server.api.participant import (
    CLOSED,
    NOT_FOUND,
    ParticipantView,
    StoreRoute,
    _plain_page,
    get_state,
)
from server.security import client_ip
from server.storage import repo
from server.study import panel, reminders, sessions, withdrawal
from server.study.recruitment import RecruitmentError

router = APIRouter(
    tags=["participant"],
    responses=errors(400, 404, 409, 410, 413, 429, 503),
    route_class=StoreRoute,
)


FULL = _plain_page(
    "This study is full",
    "This study has all the participants it needs. Thank you for your interest.",
)


def _busy(wait_s: float) -> HTMLResponse:
    """The open link's rate limits (server/api/limits.py): come back later, nothing made."""
    after = retry_after(wait_s)
    minutes = max(1, round(after / 60))
    return HTMLResponse(
        _plain_page(
            "Too many new participants at once",
            "This study's link is taking no more new participants from your network just "
            f"now. Please open it again in {minutes} minute{'s' if minutes > 1 else ''}.",
        ),
        status_code=429,
        headers={"Retry-After": str(after), "Cache-Control": "no-store"},
    )


@router.get("/s/{token}", response_class=HTMLResponse, include_in_schema=False)
def open_link(token: str, request: Request, session: SessionDep) -> Any:
    """A study's open link, e.g. Prolific's `/s/TOKEN?PROLIFIC_PID=..&STUDY_ID=..&SESSION_ID=..`:
    the participant's place (made with the next assignment on their first visit, found again
    on the next) and a redirect to their /p/{code}, without the panel's parameters."""
    query = request.query_params.multi_items()
    limits = request.app.state.limits
    address = client_ip(request)
    if wait := limits.arrivals.take(f"addr:{address}"):
        return _busy(wait)

    def admit() -> None:  # before a new place is made: per address, per study link
        if wait := limits.new_place(address, token):
            raise panel.Limited(wait)

    try:
        code, how = panel.open_link(token, query, admit=admit)
    except RecruitmentError as exc:  # the message names parameters, never echoes a value
        return HTMLResponse(
            _plain_page("This link is not complete", html.escape(str(exc))), status_code=400
        )
    except panel.Limited as exc:
        return _busy(exc.wait_s)
    if code is None:
        if how == "full":
            return HTMLResponse(FULL, status_code=410)
        return HTMLResponse(
            CLOSED if how == "closed" else NOT_FOUND, status_code=410 if how == "closed" else 404
        )
    # (panel.open_link wrote the place in its own transaction.) The page's own parameters
    # (e.g. dpr) go along.
    st = panel.study_by_token(session, token)
    if st is None:  # deleted meanwhile
        return HTMLResponse(NOT_FOUND, status_code=404)
    rec = repo.study_protocol(st).recruitment
    rest = panel.page_query(rec, query)
    if how == "found" and rec is not None:  # back for a later session: its link's parameters
        found = repo.participant_by_code(session, code)
        if found is not None:
            sessions.note_panel_visit(session, found, rec.parse(query))
    return RedirectResponse(
        f"/p/{code}{rest}", status_code=303, headers={"Cache-Control": "no-store"}
    )


class WithdrawBody(BaseModel):
    # must be true (the page asks first): anything else is a validation error like any other
    confirm: Literal[True] = Field(..., description="true: the participant confirmed")
    reason: str = Field("", max_length=500, description="optional, the participant's words")


@router.post("/api/p/{code}/withdraw", response_model=ParticipantView)
def withdraw(
    code: str, body: WithdrawBody, request: Request, session: SessionDep
) -> dict[str, Any]:
    """Withdraw from the study (after the page's confirmation): any running trial ends
    (interrupted, `withdrawn`), the protocol's data rule applies, and the answer is the final
    view (its message, and the panel's return URL if any). Repeating it changes nothing."""
    try:
        done = withdrawal.withdraw(request.app.state.live, code, body.reason)
    except withdrawal.NotWithdrawable:
        raise HTTPException(404, "unknown participant link") from None
    replays = getattr(request.app.state, "replays", None)  # admin_live.Replays
    if done.get("deleted") and replays is not None:  # their data are gone: so are replays
        replays.stop_trials(set(done["deleted"].get("trial_ids", [])))
    gone = repo.participant_by_code(session, code)
    if gone is not None:  # no reminder for someone who has withdrawn: their address goes now
        reminders.forget_address(session, gone, "withdrawn")
    return get_state(code, request, session)  # read after the withdrawal's own transactions
