"""Who may open a participant's 3D view (`/view/{token}/`, its page, assets and WebSocket):
their own page, or staff with live rights.

- The participant's page: every participant API answer that gives the page its `view_url`
  also sets the cookie `psn_view` (HttpOnly, SameSite=Strict, Secure behind HTTPS) for that
  view's path only, holding the view's key (`LiveSession.view_key`, random, in this host's
  memory with the view); the view's requests carry it, a copied URL does not.
- Staff: a session of a role with live rights (`LIVE_ROLES`: admin, experimenter; the live
  monitor embeds the view). An analyst reads and exports only: no view.

Anything else is answered as an unknown view (404; a WebSocket handshake 403). With
`PSNLAB_VIEW_DIRECT=1` nginx asks `/view/{token}/-/upstream` with the request's cookies, so
the same rule decides before nginx connects the socket itself."""

from __future__ import annotations

import secrets
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from server.api.auth import RUN_ROLES, optional_staff

COOKIE = "psn_view"
LIVE_ROLES = RUN_ROLES  # the staff who may watch a participant's view live


def page_may_open(live: Any, token: str, conn: HTTPConnection) -> bool:
    """The request carries the view's key (the participant's own page)."""
    s = live.view_session(token)
    key = conn.cookies.get(COOKIE)
    return bool(s is not None and key and secrets.compare_digest(key, s.view_key))


def staff_may_watch(conn: HTTPConnection) -> bool:
    staff = optional_staff(conn)
    return staff is not None and not staff.must_change_password and staff.role in LIVE_ROLES


def make_allow(app: Any):  # -> proxy.ViewAllow
    """The `allow(token, connection)` of the participants' view router."""

    async def allow(token: str, conn: HTTPConnection | None) -> bool:
        if conn is None:
            return False
        if page_may_open(app.state.live, token, conn):
            return True
        return await run_in_threadpool(staff_may_watch, conn)  # a database read

    return allow
