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
from server.api.participant import (
    CLOSED,
    NOT_FOUND,
    ParticipantView,
    StoreRoute,
    _plain_page,
    get_state,
)
from server.storage import repo
from server.study import panel, withdrawal
from server.study.recruitment import RecruitmentError

router = APIRouter(
    tags=["participant"], responses=errors(400, 404, 409, 410, 503), route_class=StoreRoute
)


@router.get("/s/{token}", response_class=HTMLResponse, include_in_schema=False)
def open_link(token: str, request: Request, session: SessionDep) -> Any:
    """A study's open link, e.g. Prolific's `/s/TOKEN?PROLIFIC_PID=..&STUDY_ID=..&SESSION_ID=..`:
    the participant's place (made with the next assignment on their first visit, found again
    on the next) and a redirect to their /p/{code}, without the panel's parameters."""
    query = request.query_params.multi_items()
    try:
        code, how = panel.open_link(token, query)
    except RecruitmentError as exc:  # the message names parameters, never echoes a value
        return HTMLResponse(
            _plain_page("This link is not complete", html.escape(str(exc))), status_code=400
        )
    if code is None:
        return HTMLResponse(
            CLOSED if how == "closed" else NOT_FOUND, status_code=410 if how == "closed" else 404
        )
    # (panel.open_link wrote the place in its own transaction.) The page's own parameters
    # (e.g. dpr) go along.
    st = panel.study_by_token(session, token)
    if st is None:  # deleted meanwhile
        return HTMLResponse(NOT_FOUND, status_code=404)
    rest = panel.page_query(repo.study_protocol(st).recruitment, query)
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
        withdrawal.withdraw(request.app.state.live, code, body.reason)
    except withdrawal.NotWithdrawable:
        raise HTTPException(404, "unknown participant link") from None
    return get_state(code, request, session)  # read after the withdrawal's own transactions
