"""The FastAPI application: routers, static pages, security headers."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from server import __version__
from server.api import health, participant
from server.config import ROOT, get_settings
from server.logs import setup_logging
from server.storage import db
from server.study import engine
from server.study.live import Live
from server.study.runner import lock_memory

log = logging.getLogger("psnlab")

SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "SAMEORIGIN",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=()",
}


def create_app(with_view: bool | None = None) -> FastAPI:
    """The app; `with_view=False` (or PSNLAB_VIEWS=false) runs trials without viser views
    (API-only tests, headless bot studies)."""
    settings = get_settings()
    with_view = settings.views if with_view is None else with_view
    setup_logging(settings.log_json)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # A trial still "running" in the database was cut short by a crash or a stop.
        with db.session_scope() as session:
            n = engine.interrupt_running(session, reason="server_restart")
        if n:
            log.warning("marked %d trials interrupted after a restart", n)
        app.state.live = Live(settings, with_view=with_view)
        lock_memory()  # the app relays every control and view frame: no page-fault stalls
        yield
        app.state.live.shutdown()

    app = FastAPI(title="PSN Lab", version=__version__, lifespan=lifespan,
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
    app.include_router(participant.router)
    from server.api import admin, admin_live, admin_pages, auth

    app.include_router(auth.router)
    app.include_router(admin.router)
    app.include_router(admin_live.router)
    app.include_router(admin_pages.router)
    app.include_router(admin_live.make_replay_view_router(app))

    from server.stream.proxy import make_view_router

    app.include_router(make_view_router(lambda token: app.state.live.port_of(token)))
    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(ROOT / "web" / "static" / "favicon.svg", media_type="image/svg+xml")

    app.mount("/static", StaticFiles(directory=ROOT / "web" / "static"), name="static")
    log.info("app created", extra={"fields": {"database": settings.database_url.split("://")[0]}})
    return app
