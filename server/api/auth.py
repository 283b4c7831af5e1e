"""Staff accounts at /admin: login, sessions, roles, CSRF and the login back-off.

A session is a random token in an `HttpOnly`, `SameSite=Strict` cookie (`Secure` behind HTTPS);
the database keeps only its sha256 (`admin_sessions.token_hash`) and the session's CSRF token.
Every state-changing request must carry that CSRF token in the `X-CSRF-Token` header or a
`csrf_token` form field; the login form, which has no session yet, uses a double-submit cookie.

Roles: `admin` (everything, manages accounts), `experimenter` (runs studies), `analyst` (reads
and exports only). A participant's code is not a credential here: only the session cookie is.

A new account's password is a one-time password: until its owner sets their own (an
`account.password_changed` event, so no schema change), every page sends them to
/admin/password and every API answers 403. Changing one's password ends the account's other
sessions; deactivating an account ends all of them.

The client of a request is `server.security.client_ip` (X-Forwarded-For only from
`PSNLAB_TRUSTED_PROXIES`). /docs, /redoc and /openapi.json are for logged-in staff only."""

from __future__ import annotations

import datetime as dt
import ipaddress
import math
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, Form, HTTPException, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from pydantic import BaseModel, Field
from sqlalchemy import delete, select
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from server.api import errors
from server.api.deps import SessionDep
from server.api.templates import templates
from server.config import get_settings
from server.security import (
    HashBusy,
    client_ip,
    hash_password,
    login_queue_full,
    new_token,
    token_hash,
    verify_login,
    verify_password,
)
from server.storage import db, repo
from server.storage.models import AdminSession, Event, Experimenter, utcnow

COOKIE = "psn_admin"
LOGIN_COOKIE = "psn_login_csrf"
CSRF_HEADER = "x-csrf-token"
SESSION_HOURS = 8
MIN_PASSWORD = 12
READ_ROLES = frozenset({"admin", "experimenter", "analyst"})
RUN_ROLES = frozenset({"admin", "experimenter"})
ADMIN_ROLES = frozenset({"admin"})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

router = APIRouter(tags=["admin-auth"], responses=errors(400, 401, 403, 422, 429, 503))


# -- login back-off ----------------------------------------------------------------------------


class LoginBackoff:
    """Failed logins counted per (account, client) and per client, never per account alone: an
    attacker can slow down only themselves, never lock the account's owner out.

    After `PAIR_FREE` failures for one account from one client, or `CLIENT_FREE` failures from
    one client over all the names it tried, that client waits before its next attempt is even
    checked: 1 s after the first failure past the free ones, then 2, 4, 8 ... capped at
    `CAP_S` (5 minutes), counted from the latest failure (answered 429 with Retry-After). A
    key's count is forgotten `FORGET_S` after its latest failure; a successful login clears
    its (account, client) count. A client is an IP address (an IPv6 client: its /64, which
    one host may own whole). The owner, from a client that has not failed, is never made to
    wait, however many clients fail on the account.

    Why these numbers: three typos are free; ten failures from one client allow a lab behind
    one NAT address its own mistakes; past them an attacker gets about 300 guesses a day per
    address (at the cap): hopeless against 12-character passwords. Password checks run one
    at a time (server/security.py), so many addresses together get at most one guess per
    hash time, about 0.1 s. Process memory is enough: the app runs its trials in one
    process (settings.workers = 0)."""

    PAIR_FREE = 3
    CLIENT_FREE = 10
    BASE_S = 1.0
    CAP_S = 300.0
    FORGET_S = 900.0
    MAX_KEYS = 10_000  # past it, forgotten counts are dropped: a flood cannot grow memory

    def __init__(self) -> None:
        self._fails: dict[str, tuple[int, float]] = {}  # key -> (failures, latest, monotonic)
        self._lock = threading.Lock()

    @staticmethod
    def _keys(account: str, client: str) -> tuple[str, str]:
        try:
            ip = ipaddress.ip_address(client)
            if ip.version == 6:
                client = str(ipaddress.ip_network(f"{ip}/64", strict=False))
        except ValueError:
            pass
        return f"pair:{account.lower()}|{client}", f"client:{client}"

    def _wait(self, key: str, free: int, now: float) -> float:
        n, latest = self._fails.get(key, (0, 0.0))
        if n <= free or now - latest > self.FORGET_S:
            return 0.0
        return latest + min(self.BASE_S * 2 ** (n - free - 1), self.CAP_S) - now

    def retry_after(self, account: str, client: str) -> int:
        """Seconds until `client` may try `account` again (0: now)."""
        pair, own = self._keys(account, client)
        now = time.monotonic()
        with self._lock:
            wait = max(
                self._wait(pair, self.PAIR_FREE, now), self._wait(own, self.CLIENT_FREE, now)
            )
        return math.ceil(wait) if wait > 0 else 0

    def fail(self, account: str, client: str) -> None:
        now = time.monotonic()
        with self._lock:
            for key in self._keys(account, client):
                n, latest = self._fails.get(key, (0, now))
                self._fails[key] = (1 if now - latest > self.FORGET_S else n + 1, now)
            if len(self._fails) > self.MAX_KEYS:
                for k in [k for k, (_, t) in self._fails.items() if now - t > self.FORGET_S]:
                    del self._fails[k]

    def succeed(self, account: str, client: str) -> None:
        with self._lock:
            self._fails.pop(self._keys(account, client)[0], None)

    def reset(self) -> None:
        with self._lock:
            self._fails.clear()


limiter = LoginBackoff()


# -- sessions --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Staff:
    """The logged-in account of a request."""

    id: int
    username: str
    role: str
    csrf_token: str
    must_change_password: bool
    session_hash: str = ""  # this session's row (admin_sessions.token_hash)

    @property
    def actor(self) -> str:
        return f"experimenter:{self.username}"

    @property
    def can_run(self) -> bool:
        return self.role in RUN_ROLES


class NotLoggedIn(HTTPException):
    def __init__(self) -> None:
        super().__init__(401, "log in first")


def _must_change(session: Any, e: Experimenter) -> bool:
    return (
        session.scalar(
            select(Event.id)
            .where(
                Event.action == "account.password_changed",
                Event.actor == f"experimenter:{e.username}",
            )
            .limit(1)
        )
        is None
    )


def _aware(t: dt.datetime) -> dt.datetime:
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)  # SQLite returns naive UTC


def lookup_session(token: str | None) -> Staff | None:
    if not token or len(token) > 100:
        return None
    # its own session, not the request's: an expired row's deletion is kept even when the
    # request is then refused (and a refusal rolls the request's session back)
    with db.session_scope() as s:
        row = s.scalar(select(AdminSession).where(AdminSession.token_hash == token_hash(token)))
        if row is None:
            return None
        if _aware(row.expires_at) <= utcnow():
            s.delete(row)
            return None
        e = row.experimenter
        if not e.active:
            return None
        return Staff(e.id, e.username, e.role, row.csrf_token, _must_change(s, e), row.token_hash)


def optional_staff(conn: HTTPConnection) -> Staff | None:
    if hasattr(conn.state, "staff"):  # looked up once per request
        return conn.state.staff
    staff = lookup_session(conn.cookies.get(COOKIE))
    conn.state.staff = staff
    return staff


async def _check_csrf(request: Request, staff: Staff) -> None:
    if request.method in SAFE_METHODS:
        return
    sent: object = request.headers.get(CSRF_HEADER)
    if sent is None and request.headers.get("content-type", "").startswith(
        ("application/x-www-form-urlencoded", "multipart/form-data")
    ):
        sent = (await request.form()).get("csrf_token")
    if not isinstance(sent, str) or not secrets.compare_digest(sent, staff.csrf_token):
        raise HTTPException(403, "missing or wrong CSRF token: reload the page and try again")


def require(roles: frozenset[str], *, allow_unchanged_password: bool = False):
    """A dependency: a valid session with one of `roles`; CSRF checked on unsafe methods."""

    async def dependency(request: Request) -> Staff:
        staff = optional_staff(request)
        if staff is None:
            raise NotLoggedIn()
        await _check_csrf(request, staff)
        if staff.must_change_password and not allow_unchanged_password:
            raise HTTPException(403, "set your own password first at /admin/password")
        if staff.role not in roles:
            raise HTTPException(403, f"your role ({staff.role}) may not do this")
        return staff

    return dependency


def require_connection(roles: frozenset[str] = READ_ROLES):
    """Like `require` for WebSockets and plain reads (no CSRF: nothing changes)."""

    def dependency(conn: HTTPConnection) -> Staff:
        staff = optional_staff(conn)
        if staff is None:
            raise NotLoggedIn()
        if staff.must_change_password or staff.role not in roles:
            raise HTTPException(403, "not allowed")
        return staff

    return dependency


Reader = Annotated[Staff, Depends(require(READ_ROLES))]
Runner = Annotated[Staff, Depends(require(RUN_ROLES))]
AdminOnly = Annotated[Staff, Depends(require(ADMIN_ROLES))]


def _set_cookie(response: Response, name: str, value: str, max_age: int) -> None:
    response.set_cookie(
        name,
        value,
        max_age=max_age,
        httponly=True,
        samesite="strict",
        secure=get_settings().secure_cookies,
        path="/",
    )


def _busy() -> HTTPException:
    return HTTPException(
        503,
        "the server is busy checking other logins: try again in a few seconds",
        headers={"Retry-After": "2"},
    )


def login(username: str, password: str, ip: str) -> tuple[str, Staff]:
    """Check the password; raise HTTPException 429 (this client must wait, see LoginBackoff),
    503 (too many logins waiting for a password check) or 401; return the new session's token
    and account."""
    username = username.replace("\x00", "")[:80]  # PostgreSQL text never holds NUL
    wait = limiter.retry_after(username, ip)
    if wait:
        raise HTTPException(
            429,
            f"too many failed logins: try again in {wait} s",
            headers={"Retry-After": str(wait)},
        )
    if login_queue_full():
        raise _busy()
    with db.session_scope() as s:  # no connection held while the hash is checked
        row = s.execute(
            select(Experimenter.id, Experimenter.password_hash, Experimenter.active).where(
                Experimenter.username == username
            )
        ).first()
    try:
        # Verify against a dummy hash for unknown users, so that timing tells nothing.
        ok = verify_login(row.password_hash if row else _DUMMY_HASH, password)
    except HashBusy:
        raise _busy() from None
    if ok and row is not None and row.active:
        with db.session_scope() as s:
            e = s.get(Experimenter, row.id)
            if e is not None and e.active and e.password_hash == row.password_hash:
                limiter.succeed(username, ip)
                token = new_token()
                csrf = secrets.token_urlsafe(32)
                now = utcnow()
                s.execute(delete(AdminSession).where(AdminSession.expires_at < now))
                s.add(
                    AdminSession(
                        token_hash=token_hash(token),
                        csrf_token=csrf,
                        experimenter_id=e.id,
                        created_at=now,
                        expires_at=now + dt.timedelta(hours=SESSION_HOURS),
                    )
                )
                repo.log_event(s, f"experimenter:{e.username}", "auth.login", payload={"ip": ip})
                return token, Staff(
                    e.id, e.username, e.role, csrf, _must_change(s, e), token_hash(token)
                )
    with db.session_scope() as s:  # its own transaction: the refusal is kept
        repo.log_event(s, f"ip:{ip}", "auth.login_failed", payload={"username": username})
    limiter.fail(username, ip)
    raise HTTPException(401, "wrong username or password")


_DUMMY_HASH = hash_password(secrets.token_urlsafe(16))


def end_sessions(session: Any, account_id: int, keep: str = "") -> int:
    """Delete the account's sessions but the one whose token hash is `keep`; their count."""
    stmt = delete(AdminSession).where(AdminSession.experimenter_id == account_id)
    if keep:
        stmt = stmt.where(AdminSession.token_hash != keep)
    return session.execute(stmt).rowcount or 0


def set_password(staff: Staff, current: str, new: str, repeat: str | None = None) -> None:
    """Change one's own password (ValueError with a reason people can read); every other
    session of the account ends (a thief's stolen cookie, a forgotten lab PC)."""
    if repeat is not None and new != repeat:
        raise ValueError("the two new passwords differ")
    if len(new) < MIN_PASSWORD:
        raise ValueError(f"a password has at least {MIN_PASSWORD} characters")
    if len(new) > 200:
        raise ValueError("a password has at most 200 characters")
    with db.session_scope() as s:  # no connection held while hashes are computed
        old = s.scalar(select(Experimenter.password_hash).where(Experimenter.id == staff.id))
    if old is None or not verify_password(old, current):
        raise ValueError("the current password is wrong")
    if verify_password(old, new):
        raise ValueError("choose a password different from the current one")
    new_hash = hash_password(new)
    with db.session_scope() as s:
        e = s.get(Experimenter, staff.id)
        if e is None or e.password_hash != old:
            raise ValueError("the password was changed meanwhile: log in again")
        e.password_hash = new_hash
        ended = end_sessions(s, e.id, keep=staff.session_hash)
        repo.log_event(
            s, staff.actor, "account.password_changed", payload={"sessions_ended": ended}
        )


# -- routes ----------------------------------------------------------------------------------


def _templates() -> Jinja2Templates:
    return templates


def _safe_next(target: str | None) -> str:
    # Only our own pages: never an absolute or protocol-relative URL (an open redirect).
    if (
        target
        and (target.startswith("/admin") or target in DOC_PAGES)
        and not target.startswith("//")
    ):
        return target
    return "/admin"


@router.get("/admin/login", response_class=HTMLResponse, include_in_schema=False)
def login_page(request: Request, next: str | None = None) -> Response:
    csrf = request.cookies.get(LOGIN_COOKIE) or secrets.token_urlsafe(24)
    response = _templates().TemplateResponse(
        request,
        "login.html",
        {"csrf_token": csrf, "next": _safe_next(next), "error": None, "staff": None},
    )
    _set_cookie(response, LOGIN_COOKIE, csrf, 3600)
    return response


@router.post("/admin/login", include_in_schema=False)
def login_form(
    request: Request,
    username: Annotated[str, Form(max_length=200)],
    password: Annotated[str, Form(max_length=200)],
    csrf_token: Annotated[str, Form()] = "",
    next: Annotated[str, Form()] = "/admin",
) -> Response:
    cookie = request.cookies.get(LOGIN_COOKIE, "")
    error, status, headers = None, 200, None
    if not cookie or not secrets.compare_digest(cookie, csrf_token):
        error, status = "Your login form expired: please try again.", 403
    else:
        try:
            token, staff = login(username, password, client_ip(request))
        except HTTPException as exc:
            error, status, headers = str(exc.detail), exc.status_code, exc.headers
    if error:
        csrf = secrets.token_urlsafe(24)
        response = _templates().TemplateResponse(
            request,
            "login.html",
            {
                "csrf_token": csrf,
                "next": _safe_next(next),
                "error": error,
                "staff": None,
                "username": username,
            },
            status_code=status,
            headers=headers,
        )
        _set_cookie(response, LOGIN_COOKIE, csrf, 3600)
        return response
    target = "/admin/password" if staff.must_change_password else _safe_next(next)
    redirect = RedirectResponse(target, status_code=303)
    _set_cookie(redirect, COOKIE, token, SESSION_HOURS * 3600)
    redirect.delete_cookie(LOGIN_COOKIE, path="/")
    return redirect


class LoginAnswer(BaseModel):
    csrf_token: str = Field(description="send it as X-CSRF-Token with every unsafe request")
    role: str
    username: str
    must_change_password: bool


class Ok(BaseModel):
    ok: bool


@router.post("/api/admin/login", response_model=LoginAnswer)
def login_api(request: Request, body: dict[str, str]) -> JSONResponse:
    """For scripts: `{username, password}` -> the session cookie and `{csrf_token, role}`.
    (A JSON body cannot be sent cross-site without CORS, which the app does not allow.)"""
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        raise HTTPException(415, "send JSON")
    token, staff = login(
        str(body.get("username", ""))[:200], str(body.get("password", ""))[:200], client_ip(request)
    )
    response = JSONResponse(
        {
            "csrf_token": staff.csrf_token,
            "role": staff.role,
            "username": staff.username,
            "must_change_password": staff.must_change_password,
        }
    )
    _set_cookie(response, COOKIE, token, SESSION_HOURS * 3600)
    return response


def _logout(request: Request, staff: Staff, s: Session) -> None:
    token = request.cookies.get(COOKIE)
    if token:
        s.execute(delete(AdminSession).where(AdminSession.token_hash == token_hash(token)))
    repo.log_event(s, staff.actor, "auth.logout")


@router.post("/admin/logout", include_in_schema=False)
def logout_form(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
    s: SessionDep,
) -> Response:
    _logout(request, staff, s)
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(COOKIE, path="/")
    return response


@router.post("/api/admin/logout", response_model=Ok)
def logout_api(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
    s: SessionDep,
) -> JSONResponse:
    _logout(request, staff, s)
    response = JSONResponse({"ok": True})
    response.delete_cookie(COOKIE, path="/")
    return response


@router.get("/admin/password", response_class=HTMLResponse, include_in_schema=False)
def password_page(request: Request) -> Response:
    staff = optional_staff(request)
    if staff is None:
        return RedirectResponse("/admin/login?next=" + quote("/admin/password"), status_code=303)
    return _templates().TemplateResponse(
        request, "password.html", {"staff": staff, "error": None, "done": False}
    )


@router.post("/admin/password", include_in_schema=False)
def password_form(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
    current: Annotated[str, Form(max_length=200)],
    new: Annotated[str, Form(max_length=200)],
    repeat: Annotated[str, Form(max_length=200)],
) -> Response:
    try:
        set_password(staff, current, new, repeat)
    except ValueError as exc:
        return _templates().TemplateResponse(
            request,
            "password.html",
            {"staff": staff, "error": str(exc), "done": False},
            status_code=422,
        )
    return RedirectResponse("/admin?password=changed", status_code=303)


@router.post("/api/admin/password", response_model=Ok)
def password_api(
    body: dict[str, str],
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
) -> dict[str, bool]:
    """`{current, new}`: set one's own password (at least 12 characters)."""
    try:
        set_password(staff, str(body.get("current", "")), str(body.get("new", "")))
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    return {"ok": True}


class Me(BaseModel):
    username: str
    role: str
    must_change_password: bool


@router.get("/api/admin/me", response_model=Me)
def me(
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
) -> dict[str, Any]:
    return {
        "username": staff.username,
        "role": staff.role,
        "must_change_password": staff.must_change_password,
    }


# -- the API's own documentation: staff only ---------------------------------------------------

DOC_PAGES = ("/docs", "/redoc")


def _reads_docs(request: Request) -> bool:
    staff = optional_staff(request)
    return staff is not None and not staff.must_change_password


@router.get("/openapi.json", include_in_schema=False)
def openapi_schema(request: Request) -> Response:
    """The OpenAPI schema (FastAPI's own route is off: create_app(openapi_url=None))."""
    if not _reads_docs(request):
        return JSONResponse({"detail": "log in first"}, status_code=401)
    return JSONResponse(request.app.openapi())


@router.get("/docs", include_in_schema=False)
def swagger_page(request: Request) -> Response:
    if not _reads_docs(request):
        return RedirectResponse("/admin/login?next=/docs", status_code=303)
    return get_swagger_ui_html(openapi_url="/openapi.json", title="PSN Lab API")


@router.get("/redoc", include_in_schema=False)
def redoc_page(request: Request) -> Response:
    if not _reads_docs(request):
        return RedirectResponse("/admin/login?next=/redoc", status_code=303)
    return get_redoc_html(openapi_url="/openapi.json", title="PSN Lab API")
