"""Liveness and readiness: is the database reachable, and does it take writes?"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from server import __version__
from server.storage import db

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str = Field(description="ok | degraded")
    database: str = Field(description="ok, or why it cannot be reached")
    store: str = Field(description="ok, or `cannot write: <why>`")
    held_writes: int = Field(description="trial ends waiting for the database")
    version: str


@router.get(
    "/health",
    response_model=Health,
    responses={
        503: {
            "model": Health,
            "description": "Degraded: the database cannot be reached or cannot write",
        }
    },
)
def health(request: Request) -> JSONResponse:
    database = store = "ok"
    try:
        db.check_connection()
    except db.DatabaseUnavailable as exc:
        database = str(exc)
        store = "cannot write: the database cannot be reached"
    else:
        try:
            db.check_writable()
        except db.StoreUnavailable as exc:
            store = f"cannot write: {exc}"
    live = getattr(request.app.state, "live", None)
    held = len(live.outbox.held()) if live is not None else 0
    if held and store == "ok" and live is not None:
        live.outbox.kick()  # the store takes writes again: no need to wait for the back-off
    ok = database == "ok" and store == "ok"
    return JSONResponse(
        {
            "status": "ok" if ok else "degraded",
            "database": database,
            "store": store,
            "held_writes": held,
            "version": __version__,
        },
        status_code=200 if ok else 503,
    )
