"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from server import __version__
from server.storage import db

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    database: str
    version: str


@router.get("/health", response_model=Health)
def health() -> JSONResponse:
    try:
        db.check_connection()
        status, database, code = "ok", "ok", 200
    except db.DatabaseUnavailable as exc:
        status, database, code = "degraded", str(exc), 503
    return JSONResponse({"status": status, "database": database, "version": __version__},
                        status_code=code)
