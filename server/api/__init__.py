"""HTTP and WebSocket routers. Thin: they validate, call the study engine, and answer."""

from typing import Any

from pydantic import BaseModel


class Problem(BaseModel):
    """Every error answer: one sentence a person can act on."""

    detail: Any


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The documented error answers of a router (OpenAPI `responses`)."""
    text = {
        400: "Bad request",
        401: "No valid session",
        403: "Not allowed (role or CSRF)",
        404: "Not found",
        409: "Conflicts with the current state",
        410: "Gone",
        413: "Too large",
        422: "Invalid input",
        429: "Too many attempts",
        503: "Temporarily unavailable",
    }
    return {c: {"model": Problem, "description": text[c]} for c in codes}
