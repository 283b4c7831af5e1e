"""The FastAPI application: routers, static pages, security headers."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from server import __version__
from server.api import health, participant, recruitment
from server.api.limits import BodyLimits, Limits
from server.config import ROOT, get_settings
from server.logs import setup_logging
from server.study.hosts import HostLease
from server.study.live import Live
from server.study.tick_tuning import lock_memory

log = logging.getLogger("psnlab")

SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=()",
}

# Content-Security-Policy. Our pages (participant and dashboard) load scripts, styles and
# workers from /static only, no inline script or style attribute; they talk to our origin
# only (fetch, the control WebSocket: 'self' covers ws(s) of the same host) and embed only our
# own views. Nothing may frame them.
PAGE_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self'; "
    "connect-src 'self'; worker-src 'self'; frame-src 'self'; object-src 'none'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
# viser's page (proxied at /view/{token}/ and /admin/replay-view/{token}/): one HTML file
# whose inline script decompresses its bundle with WebAssembly and runs it as inline module
# and style elements, plus the script and style server/stream/proxy.py injects; three.js
# evaluates a string (needs 'unsafe-eval', which covers WebAssembly too), fetches its
# environment map and WebAssembly from data: URLs, loads data: images and starts a blob:
# worker (each seen refused in chromium under a stricter policy). Its content is fixed
# (nothing of the request is reflected in it). Framed by our own pages only.
VIEW_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval'; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "connect-src 'self' data: blob:; worker-src 'self' blob:; object-src 'none'; "
    "base-uri 'self'; form-action 'none'; frame-ancestors 'self'"
)
VIEW_PREFIXES = ("/view/", "/admin/replay-view/")
# FastAPI's /docs and /redoc (staff only): an inline start-up script and the UI from jsDelivr.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
    "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net "
    "https://fonts.googleapis.com; font-src https://fonts.gstatic.com; "
    "img-src 'self' data: https://fastapi.tiangolo.com https://cdn.redoc.ly; "
    "worker-src blob:; connect-src 'self'; object-src 'none'; "
    "base-uri 'self'; frame-ancestors 'none'"
)


def page_headers(path: str) -> dict[str, str]:
    """The security headers of an answer at `path` (every answer: JSON with a CSP is fine)."""
    if path.startswith(VIEW_PREFIXES):
        return {
            **SECURITY_HEADERS,
            "Content-Security-Policy": VIEW_CSP,
            "X-Frame-Options": "SAMEORIGIN",
        }
    csp = DOCS_CSP if path in ("/docs", "/redoc") else PAGE_CSP
    return {**SECURITY_HEADERS, "Content-Security-Policy": csp, "X-Frame-Options": "DENY"}


def create_app(with_view: bool | None = None) -> FastAPI:
    """The app; `with_view=False` (or PSNLAB_VIEWS=false) runs trials without viser views
    (API-only tests, headless bot studies)."""
    settings = get_settings()
    with_view = settings.views if with_view is None else with_view
    host_name = settings.app_host_name()
    setup_logging(settings.log_json)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # This host's trials still "running" in the database were cut short by a crash or a
        # stop; those of other hosts are theirs (reaped only once their lease expires).
        lease = HostLease(settings.database_url, settings.app_host_name(), settings.host_lease_s)
        n = lease.start()
        if n:
            log.warning("marked %d trials interrupted after a restart", n)
        app.state.live = Live(settings, with_view=with_view)
        app.state.lease = lease
        lock_memory()  # the app relays every control and view frame: no page-fault stalls
        yield
        app.state.live.shutdown()
        lease.stop()

    # /docs, /redoc and /openapi.json are server/api/auth.py's: staff only.
    app = FastAPI(
        title="PSN Lab",
        version=__version__,
        lifespan=lifespan,
        description="Human-subject studies of learning-aware shared autonomy.",
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )

    # Request bodies bounded per route class before they are read (server/api/limits.py):
    # added first, so that its 413s pass through the security headers below.
    app.add_middleware(BodyLimits, settings=settings)
    app.state.limits = Limits(settings)  # the participant door's rate limits

    @app.middleware("http")
    async def security_headers(request: Request, call_next) -> Response:
        response = await call_next(request)
        response.headers["X-PSNLab-Host"] = host_name  # which host answered (behind a proxy)
        for k, v in page_headers(request.url.path).items():
            response.headers.setdefault(k, v)
        if settings.secure_cookies:
            response.headers.setdefault("Strict-Transport-Security", "max-age=31536000")
        return response

    app.include_router(health.router)
    app.include_router(participant.router)
    app.include_router(recruitment.router)  # /s/{token} open links, withdrawal
    from server.api import participant_sessions

    app.include_router(participant_sessions.router)  # studies over days: calendar, reminders
    from server.api import admin, admin_estimators, admin_live, admin_pages, auth

    app.include_router(auth.router)
    app.include_router(admin.router)
    app.include_router(admin_estimators.router)
    from server.api import admin_sessions

    app.include_router(admin_sessions.router)  # studies over days: the experimenter's day
    app.include_router(admin_live.router)
    app.include_router(admin_pages.router)
    app.include_router(admin_live.make_replay_view_router(app))

    from server.api.view_access import make_allow
    from server.stream.proxy import make_view_router

    app.include_router(  # a view opens to its participant's page and to staff with live rights
        make_view_router(
            lambda token: app.state.live.port_of(token),
            direct=settings.view_direct,
            allow=make_allow(app),
        )
    )

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(ROOT / "web" / "static" / "favicon.svg", media_type="image/svg+xml")

    app.mount("/static", StaticFiles(directory=ROOT / "web" / "static"), name="static")
    log.info("app created", extra={"fields": {"database": settings.database_url.split("://")[0]}})
    return app
