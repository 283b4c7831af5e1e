"""Bounded input: request-body limits per route class, enforced before a body is read, and the
rate limits of the participant's door (docs/reliability.md, "Limits").

Body limits (`BodyLimits`, a middleware of the app, inside the one that adds the security
headers, so that its answers carry them): every HTTP request is of one class by its path, with
a limit from the settings:

- `upload` (a protocol file: `POST /api/admin/studies`, `POST /admin/studies`):
  `max_body_upload`, and the sender's staff session (a run role) is checked *before* the body
  is read, so that nothing of an upload without a session is parsed or spooled;
- `admin` (`/admin/...`, `/api/admin/...`): `max_body_admin`;
- `participant` (everything else: `/api/p/...`, `/p/...`, `/s/...`, the view, static):
  `max_body_participant`.

A declared `Content-Length` over the limit is answered 413 at once, the body unread (the
server then closes the connection instead of reading what follows); a chunked body (no
length) is counted as it arrives and refused with 413 the moment it passes the limit, so at
most the limit plus one chunk is ever held.

Rate limits (`RateLimiter`, a token bucket per key in this process's memory; `Limits` holds
the app's): the open link's new places per client address and per study link, its arrivals
per address, and the changing requests of each participant link. A refusal carries the
seconds until the next one is allowed (answered 429 with Retry-After)."""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

from anyio import to_thread
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.requests import cookie_parser
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.config import Settings

UPLOAD_PATHS = frozenset({"/api/admin/studies", "/admin/studies"})
ADMIN_PREFIXES = ("/api/admin/", "/admin/")


class RateLimiter:
    """`capacity` requests per `window_s` for each key, refilled evenly (a token bucket whose
    burst is the capacity). At most `max_keys` keys are remembered: past it, keys whose
    bucket is full again (nothing to remember) are dropped, then the oldest."""

    def __init__(self, capacity: int, window_s: float, max_keys: int = 20_000) -> None:
        self.capacity = float(capacity)
        self.rate = capacity / window_s  # tokens a second
        self.max_keys = max_keys
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, at)
        self._lock = threading.Lock()

    def take(self, key: str, now: float | None = None) -> float:
        """Spend one token of `key`: 0.0 if allowed, else the seconds until one is there."""
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, at = self._buckets.get(key, (self.capacity, now))
            tokens = min(self.capacity, tokens + (now - at) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                return (1.0 - tokens) / self.rate
            self._buckets[key] = (tokens - 1.0, now)
            if len(self._buckets) > self.max_keys:
                self._forget(now)
            return 0.0

    def _forget(self, now: float) -> None:
        full = [
            k for k, (t, at) in self._buckets.items() if t + (now - at) * self.rate >= self.capacity
        ]
        for k in full:
            del self._buckets[k]
        if len(self._buckets) > self.max_keys:  # a flood of live keys: the oldest go
            for k, _ in sorted(self._buckets.items(), key=lambda kv: kv[1][1])[
                : len(self._buckets) - self.max_keys
            ]:
                del self._buckets[k]


def retry_after(wait_s: float) -> int:
    """A wait as the whole seconds of a Retry-After header (at least 1)."""
    return max(1, math.ceil(wait_s))


class Limits:
    """The rate limits of one app (at `app.state.limits`), from its settings."""

    def __init__(self, settings: Settings) -> None:
        s = settings
        self.arrivals = RateLimiter(s.open_link_arrivals_per_address, 60.0)
        self.places_by_address = RateLimiter(
            s.open_link_new_per_address, s.open_link_address_window_s
        )
        self.places_by_token = RateLimiter(s.open_link_new_per_token, s.open_link_token_window_s)
        burst = s.participant_writes_burst
        self.participant_writes = RateLimiter(burst, 60.0 * burst / s.participant_writes_per_min)

    def new_place(self, address: str, token: str) -> float:
        """An open-link place is about to be made for `address` on study link `token`: 0.0,
        or how long that address (or that link) must wait."""
        wait = self.places_by_address.take(f"addr:{address}")
        if wait:
            return wait
        return self.places_by_token.take(f"token:{token}")


def route_class(path: str, settings: Settings) -> tuple[str, int]:
    """The body-limit class of a request path and its limit in bytes."""
    if path in UPLOAD_PATHS:
        return "upload", settings.max_body_upload
    if path.startswith(ADMIN_PREFIXES):
        return "admin", settings.max_body_admin
    return "participant", settings.max_body_participant


def _kib(n: int) -> str:
    return f"{n // 1024} KiB" if n >= 1024 else f"{n} bytes"


class BodyLimits:
    """The body-size limit of each route class, before the body is read (module docstring)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        kind, limit = route_class(scope["path"], self.settings)
        headers = Headers(scope=scope)
        declared = headers.get("content-length")
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                await _answer(send, 400, "Content-Length is not a number")
                return
            if length > limit:
                await _answer(
                    send, 413, f"the request body is over {_kib(limit)} ({kind} requests)"
                )
                return
        if kind == "upload" and scope["method"] == "POST":
            refusal = await to_thread.run_sync(_upload_refusal, scope)
            if refusal is not None:
                await _answer(send, *refusal)
                return
        if declared is not None:  # the server delivers no more than that: nothing to count
            await self.app(scope, receive, send)
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:  # a chunked body past the limit: no more is read
                    raise HTTPException(
                        413,
                        f"the request body is over {_kib(limit)} ({kind} requests)",
                        headers={"Connection": "close"},
                    )
            return message

        await self.app(scope, counted, send)


def _upload_refusal(scope: Scope) -> tuple[int, str] | None:
    """Why an upload is refused before its body is read: no staff session (401), or not a
    role that may create studies (403); None: go on (CSRF is checked with the form)."""
    from server.api.auth import COOKIE, RUN_ROLES, lookup_session

    token = cookie_parser(Headers(scope=scope).get("cookie", "")).get(COOKIE)
    staff = lookup_session(token)
    if staff is None:
        return 401, "log in first"
    scope.setdefault("state", {})["staff"] = staff  # looked up once (auth.optional_staff)
    if staff.must_change_password:
        return 403, "set your own password first at /admin/password"
    if staff.role not in RUN_ROLES:
        return 403, f"your role ({staff.role}) may not do this"
    return None


async def _answer(
    send: Send, status: int, detail: str, headers: dict[str, Any] | None = None
) -> None:
    """A JSON error answer sent straight away; the connection closes after it (the body, if
    any, is left unread)."""
    body = json.dumps({"detail": detail}).encode()
    raw = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
        (b"cache-control", b"no-store"),
    ]
    raw += [(k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})
