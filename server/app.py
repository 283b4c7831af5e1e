"""The FastAPI application: routers, static pages, security headers."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request, Response
from fastapi.staticfiles import StaticFiles

from server import __version__
from server.api import health
from server.config import ROOT, get_settings
from server.logs import setup_logging

log = logging.getLogger("psnlab")

SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "SAMEORIGIN",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=()",
}


def create_app() -> FastAPI:
    settings = get_settings()
    setup_logging(settings.log_json)
    app = FastAPI(title="PSN Lab", version=__version__,
                  description="Human-subject studies of learning-aware shared autonomy.")

    @app.middleware("http")
    async def security_headers(request: Request, call_next) -> Response:  # noqa: ANN001
        response = await call_next(request)
        for k, v in SECURITY_HEADERS.items():
            response.headers.setdefault(k, v)
        if settings.secure_cookies:
            response.headers.setdefault("Strict-Transport-Security", "max-age=31536000")
        return response

    app.include_router(health.router)
    app.mount("/static", StaticFiles(directory=ROOT / "web" / "static"), name="static")
    log.info("app created", extra={"fields": {"database": settings.database_url.split("://")[0]}})
    return app
