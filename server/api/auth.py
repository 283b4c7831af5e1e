"""Staff accounts at /admin: login, sessions, roles, CSRF and login rate limiting.

A session is a random token in an `HttpOnly`, `SameSite=Strict` cookie (`Secure` behind HTTPS);
the database keeps only its sha256 (`admin_sessions.token_hash`) and the session's CSRF token.
Every state-changing request must carry that CSRF token in the `X-CSRF-Token` header or a
`csrf_token` form field; the login form, which has no session yet, uses a double-submit cookie.

Roles: `admin` (everything, manages accounts), `experimenter` (runs studies), `analyst` (reads
and exports only). A participant's code is not a credential here: only the session cookie is.

A new account's password is a one-time password: until its owner sets their own (an
`account.password_changed` event, so no schema change), every page sends them to
/admin/password and every API answers 403."""

from __future__ import annotations

import datetime as dt
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import delete, select
from starlette.requests import HTTPConnection

from server.api import errors
from server.config import get_settings
from server.security import hash_password, new_token, token_hash, verify_password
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

router = APIRouter(tags=["admin-auth"], responses=errors(400, 401, 403, 422, 429))


# -- login rate limiting ---------------------------------------------------------------------

class RateLimiter:
    """At most `limit` failed logins per key within `window_s` (keys: a username, a client IP).

    Process memory is enough: the app runs its trials in one process (settings.workers = 0)."""

    def __init__(self, limit: int = 5, window_s: float = 300.0) -> None:
        self.limit, self.window_s = limit, window_s
        self._fails: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, key: str, now: float) -> deque[float]:
        q = self._fails.setdefault(key, deque())
        while q and now - q[0] > self.window_s:
            q.popleft()
        return q

    def retry_after(self, keys: list[str]) -> int:
        """Seconds until a login may be tried again for any of `keys` (0: now)."""
        now = time.monotonic()
        with self._lock:
            waits = [self.window_s - (now - q[0]) for k in keys
                     if len(q := self._recent(k, now)) >= self.limit]
        return int(max(waits) + 1) if waits else 0

    def fail(self, keys: list[str]) -> None:
        now = time.monotonic()
        with self._lock:
            for k in keys:
                self._recent(k, now).append(now)
            if len(self._fails) > 10_000:  # forget idle keys; a flood cannot grow memory
                for k in [k for k, q in self._fails.items() if not q]:
                    del self._fails[k]

    def clear(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)

    def reset(self) -> None:
        with self._lock:
            self._fails.clear()


limiter = RateLimiter()


def client_ip(conn: HTTPConnection) -> str:
    return conn.client.host if conn.client else "unknown"


# -- sessions --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Staff:
    """The logged-in account of a request."""

    id: int
    username: str
    role: str
    csrf_token: str
    must_change_password: bool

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
    return session.scalar(select(Event.id).where(
        Event.action == "account.password_changed",
        Event.actor == f"experimenter:{e.username}").limit(1)) is None


def _aware(t: dt.datetime) -> dt.datetime:
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)  # SQLite returns naive UTC


def lookup_session(token: str | None) -> Staff | None:
    if not token or len(token) > 100:
        return None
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
        return Staff(e.id, e.username, e.role, row.csrf_token, _must_change(s, e))


def optional_staff(conn: HTTPConnection) -> Staff | None:
    cached = getattr(conn.state, "staff", False)
    if cached is not False:
        return cached
    staff = lookup_session(conn.cookies.get(COOKIE))
    conn.state.staff = staff
    return staff


async def _check_csrf(request: Request, staff: Staff) -> None:
    if request.method in SAFE_METHODS:
        return
    sent = request.headers.get(CSRF_HEADER)
    if sent is None and request.headers.get("content-type", "").startswith(
            ("application/x-www-form-urlencoded", "multipart/form-data")):
        sent = (await request.form()).get("csrf_token")
    if not isinstance(sent, str) or not secrets.compare_digest(sent, staff.csrf_token):
        raise HTTPException(403, "missing or wrong CSRF token: reload the page and try again")


def require(roles: frozenset[str], *, allow_unchanged_password: bool = False):  # noqa: ANN201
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


def require_connection(roles: frozenset[str] = READ_ROLES):  # noqa: ANN201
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
    response.set_cookie(name, value, max_age=max_age, httponly=True, samesite="strict",
                        secure=get_settings().secure_cookies, path="/")


def login(username: str, password: str, ip: str) -> tuple[str, Staff]:
    """Check the password; raise HTTPException 429 (rate limited) or 401; return the new
    session's token and account."""
    username = username.replace("\x00", "")[:80]  # PostgreSQL text never holds NUL
    user_key, ip_key = f"user:{username.lower()}", f"ip:{ip}"
    wait = limiter.retry_after([user_key, ip_key])
    if wait:
        raise HTTPException(429, f"too many failed logins: try again in {wait} s",
                            headers={"Retry-After": str(wait)})
    with db.session_scope() as s:
        e = s.scalar(select(Experimenter).where(Experimenter.username == username[:80]))
        # Verify against a dummy hash for unknown users, so that timing tells nothing.
        ok = verify_password(e.password_hash if e else _DUMMY_HASH, password) and e is not None \
            and e.active
        if ok:
            limiter.clear(user_key)
            token = new_token()
            csrf = secrets.token_urlsafe(32)
            now = utcnow()
            s.execute(delete(AdminSession).where(AdminSession.expires_at < now))
            s.add(AdminSession(token_hash=token_hash(token), csrf_token=csrf,
                               experimenter_id=e.id, created_at=now,
                               expires_at=now + dt.timedelta(hours=SESSION_HOURS)))
            repo.log_event(s, f"experimenter:{e.username}", "auth.login", payload={"ip": ip})
            return token, Staff(e.id, e.username, e.role, csrf, _must_change(s, e))
    with db.session_scope() as s:  # its own transaction: the refusal is kept
        repo.log_event(s, f"ip:{ip}", "auth.login_failed", payload={"username": username[:80]})
    limiter.fail([user_key, ip_key])
    raise HTTPException(401, "wrong username or password")


_DUMMY_HASH = hash_password(secrets.token_urlsafe(16))


def set_password(staff: Staff, current: str, new: str, repeat: str | None = None) -> None:
    """Change one's own password (ValueError with a reason people can read)."""
    if repeat is not None and new != repeat:
        raise ValueError("the two new passwords differ")
    if len(new) < MIN_PASSWORD:
        raise ValueError(f"a password has at least {MIN_PASSWORD} characters")
    if len(new) > 200:
        raise ValueError("a password has at most 200 characters")
    with db.session_scope() as s:
        e = s.get(Experimenter, staff.id)
        if not verify_password(e.password_hash, current):
            raise ValueError("the current password is wrong")
        if verify_password(e.password_hash, new):
            raise ValueError("choose a password different from the current one")
        e.password_hash = hash_password(new)
        repo.log_event(s, staff.actor, "account.password_changed")


# -- routes ----------------------------------------------------------------------------------

def _templates():  # noqa: ANN202 - the shared Jinja2Templates (server/api/admin_pages.py)
    from server.api.admin_pages import templates

    return templates


def _safe_next(target: str | None) -> str:
    # Only our own pages: never an absolute or protocol-relative URL (an open redirect).
    if target and target.startswith("/admin") and not target.startswith("//"):
        return target
    return "/admin"


@router.get("/admin/login", response_class=HTMLResponse, include_in_schema=False)
def login_page(request: Request, next: str | None = None) -> Response:  # noqa: A002
    csrf = request.cookies.get(LOGIN_COOKIE) or secrets.token_urlsafe(24)
    response = _templates().TemplateResponse(request, "login.html", {
        "csrf_token": csrf, "next": _safe_next(next), "error": None, "staff": None})
    _set_cookie(response, LOGIN_COOKIE, csrf, 3600)
    return response


@router.post("/admin/login", include_in_schema=False)
def login_form(
    request: Request, username: Annotated[str, Form(max_length=200)],
    password: Annotated[str, Form(max_length=200)], csrf_token: Annotated[str, Form()] = "",
    next: Annotated[str, Form()] = "/admin",  # noqa: A002
) -> Response:
    cookie = request.cookies.get(LOGIN_COOKIE, "")
    error, status = None, 200
    if not cookie or not secrets.compare_digest(cookie, csrf_token):
        error, status = "Your login form expired: please try again.", 403
    else:
        try:
            token, staff = login(username, password, client_ip(request))
        except HTTPException as exc:
            error, status = str(exc.detail), exc.status_code
    if error:
        csrf = secrets.token_urlsafe(24)
        response = _templates().TemplateResponse(request, "login.html", {
            "csrf_token": csrf, "next": _safe_next(next), "error": error, "staff": None,
            "username": username}, status_code=status)
        _set_cookie(response, LOGIN_COOKIE, csrf, 3600)
        return response
    target = "/admin/password" if staff.must_change_password else _safe_next(next)
    response = RedirectResponse(target, status_code=303)
    _set_cookie(response, COOKIE, token, SESSION_HOURS * 3600)
    response.delete_cookie(LOGIN_COOKIE, path="/")
    return response


@router.post("/api/admin/login")
def login_api(request: Request, body: dict[str, str]) -> JSONResponse:
    """For scripts: `{username, password}` -> the session cookie and `{csrf_token, role}`.
    (A JSON body cannot be sent cross-site without CORS, which the app does not allow.)"""
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        raise HTTPException(415, "send JSON")
    token, staff = login(str(body.get("username", ""))[:200], str(body.get("password", ""))[:200],
                         client_ip(request))
    response = JSONResponse({"csrf_token": staff.csrf_token, "role": staff.role,
                             "username": staff.username,
                             "must_change_password": staff.must_change_password})
    _set_cookie(response, COOKIE, token, SESSION_HOURS * 3600)
    return response


def _end_session(request: Request) -> None:
    token = request.cookies.get(COOKIE)
    if token:
        with db.session_scope() as s:
            s.execute(delete(AdminSession).where(AdminSession.token_hash == token_hash(token)))


def _logout(request: Request, staff: Staff) -> None:
    _end_session(request)
    with db.session_scope() as s:
        repo.log_event(s, staff.actor, "auth.logout")


@router.post("/admin/logout", include_in_schema=False)
def logout_form(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
) -> Response:
    _logout(request, staff)
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(COOKIE, path="/")
    return response


@router.post("/api/admin/logout")
def logout_api(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
) -> JSONResponse:
    _logout(request, staff)
    response = JSONResponse({"ok": True})
    response.delete_cookie(COOKIE, path="/")
    return response


@router.get("/admin/password", response_class=HTMLResponse, include_in_schema=False)
def password_page(request: Request) -> Response:
    staff = optional_staff(request)
    if staff is None:
        return RedirectResponse("/admin/login?next=" + quote("/admin/password"), status_code=303)
    return _templates().TemplateResponse(request, "password.html", {
        "staff": staff, "error": None, "done": False})


@router.post("/admin/password", include_in_schema=False)
def password_form(
    request: Request,
    staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))],
    current: Annotated[str, Form(max_length=200)], new: Annotated[str, Form(max_length=200)],
    repeat: Annotated[str, Form(max_length=200)],
) -> Response:
    try:
        set_password(staff, current, new, repeat)
    except ValueError as exc:
        return _templates().TemplateResponse(request, "password.html", {
            "staff": staff, "error": str(exc), "done": False}, status_code=422)
    return RedirectResponse("/admin?password=changed", status_code=303)


@router.post("/api/admin/password")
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


@router.get("/api/admin/me")
def me(staff: Annotated[Staff, Depends(require(READ_ROLES, allow_unchanged_password=True))]
       ) -> dict[str, Any]:
    return {"username": staff.username, "role": staff.role,
            "must_change_password": staff.must_change_password}
