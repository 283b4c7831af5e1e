"""viser through the app's single origin: its page and its WebSocket under `/view/{token}/`.

viser's client derives its WebSocket URL from the page's own address: `location.href` without
the query, `http` -> `ws`, and one trailing slash dropped. So a page served at
`/view/{token}/` connects to `ws(s)://<our origin>/view/{token}` with the subprotocol
`viser-v<version>`, which we forward, unchanged, to `ws://127.0.0.1:<port>/`. The page itself
is served with `inject.js` added at the top of its <head> (keys, focus and pose hooks; see that
file).

The token -> port lookup is the caller's (the trial runner registry): `port_of(token)` returns
the port of that participant's viser server, or None for an unknown or finished view. It is
asked again on every connection, so a view reconnecting after its runner restarted reaches
the new server.

Server-path timing (for `psnlab bench e2e`; off unless `PSNLAB_SERVER_PATH_TIMING=1` when the
router is made): the control WebSocket (server/api/participant.py) stamps each control as it
arrives (`SERVER_PATH.control`), and the bridge, after writing a frame to the participant's
socket, looks in it for the pose tag (`/psn_tag`: seq, tick, t) and stamps every waiting control
of that seq or lower as reflected by it. The samples (seq, received, written, monotonic ns) are
read at `GET {prefix}/{token}/-/server-path`, a route that exists only while timing is on. One
process holds both ends (`psnlab serve` runs one app process), so an in-process ring is all it
takes; while no control waits, a frame costs one dict lookup, and a tick frame is decoded
(~6 us: zstd and msgpack of ~200 bytes) only while one does.

The view straight from nginx (`Settings.view_direct`, `PSNLAB_VIEW_DIRECT=1`, for nginx on the
app's machine): relaying every participant's 60 frames a second was most of the app's event
loop (docs/performance.md). nginx asks `GET {prefix}/{token}/-/upstream` before it upgrades the
view's socket (auth_request); the answer, 204 with `X-PSN-View-Upstream: 127.0.0.1:<port>`,
sends the socket to the view server itself, in nginx's C. Any other answer (the setting off, an
unknown or finished view) sends it to the app as before, which relays or refuses it. The page
and its assets always come from the app. Server-path timing needs the relay.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gzip
import inspect
import os
import time
from collections import deque
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import httpx
import msgspec
import websockets
import zstandard
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import PlainTextResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect as ws_connect

from server.stream.viser_host import LOOPBACK

PortLookup = Callable[[str], int | None] | Callable[[str], Awaitable[int | None]]
# Who may open a view: `allow(token, connection)`, asked on every request and connection
# after the token is known (an unknown view and a refused one answer alike: 404 / 403).
ViewAllow = Callable[[str, Any], bool] | Callable[[str, Any], Awaitable[bool]]

INJECT_JS = (Path(__file__).parent / "inject.js").read_text(encoding="utf-8")
# The participant sees the 3D view only: no viser panel, no viser notifications (e.g. its
# "software WebGL" warning, meant for a viser user, not for our participant).
INJECT_CSS = ".mantine-Notifications-root, .mantine-Paper-root { display: none !important; }"
# Headers we never pass upstream: viser needs none of the participant's credentials.
_DROP_REQUEST_HEADERS = {
    "host",
    "cookie",
    "authorization",
    "accept-encoding",
    "connection",
    "upgrade",
    "content-length",
}
_MAX_WS_MESSAGE = 50 * 1024 * 1024  # viser's own limit

SERVER_PATH_ENV = "PSNLAB_SERVER_PATH_TIMING"
UPSTREAM_HEADER = "X-PSN-View-Upstream"
TAG_NODE = "/psn_tag"  # = server/stream/scene.py TAG_NODE (that module brings viser and numpy)
_TAG_BYTES = TAG_NODE.encode()
_MAX_TICK_FRAME = 16 * 1024  # a tick's batch is ~200 bytes; larger frames carry the scene


def frame_messages(data: bytes) -> list[dict[str, Any]]:
    """The messages of one frame that viser 1.1.1's server sends: [8 bytes: msgpack size]
    [8 bytes: compressed size][zstd-compressed msgpack {messages, timestampSec,
    binaryBufferLengths}][binary buffers]. Arrays left in the binary part stay placeholders
    ({"__binary_index": i, ...}): nothing here needs them."""
    size = int.from_bytes(data[:8], "little")
    compressed = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16 : 16 + compressed], size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def pose_tag(data: bytes) -> tuple[float, float, float] | None:
    """The newest pose tag (seq, tick, t) in a tick's frame, or None (no tag, or not a tick's
    frame: a scene's replay or a frame with binary buffers, which ticks never send)."""
    if len(data) > _MAX_TICK_FRAME or len(data) < 16:
        return None
    compressed = int.from_bytes(data[8:16], "little")
    if 16 + compressed != len(data):
        return None
    inner = zstandard.ZstdDecompressor().decompress(data[16:], int.from_bytes(data[:8], "little"))
    if _TAG_BYTES not in inner:
        return None
    tag = None
    for m in msgspec.msgpack.decode(inner)["messages"]:
        if m.get("name") == TAG_NODE and m.get("type") == "SetPositionMessage":
            tag = m["position"]
    return None if tag is None else (float(tag[0]), float(tag[1]), float(tag[2]))


class ServerPath:
    """Control received by the app -> the first pose frame that reflects it (its tag's seq is
    that control's or later) written to the participant's view socket, per view token. Every
    call comes from the app's event loop: no lock. Off (`enabled` False) by default."""

    PENDING = 600  # controls waiting for a pose, per view (10 s at 60 Hz)
    SAMPLES = 20_000  # per view

    def __init__(self) -> None:
        self.enabled = False
        self._pending: dict[str, deque[tuple[int, int]]] = {}
        self._samples: dict[str, deque[tuple[int, int, int]]] = {}

    def control(self, token: str, seq: int, received: float) -> None:
        """A control of `seq` arrived at `received` (time.monotonic())."""
        if not self.enabled:
            return
        q = self._pending.get(token)
        if q is None:
            q = self._pending[token] = deque(maxlen=self.PENDING)
        elif q and seq <= q[-1][0]:
            q.clear()  # a new page (its seq starts again at 0)
        q.append((seq, int(received * 1e9)))

    def frame(self, token: str, data: bytes) -> None:
        """A frame was written to the socket of `token`'s view just now."""
        written = time.monotonic_ns()
        q = self._pending.get(token)
        if not q:
            return
        try:
            tag = pose_tag(data)
        except Exception:  # a frame we cannot read: never let timing break the stream
            return
        if tag is None:
            return
        seq = tag[0]
        out = self._samples.get(token)
        if out is None:
            out = self._samples[token] = deque(maxlen=self.SAMPLES)
        while q and q[0][0] <= seq:
            s, received = q.popleft()
            out.append((s, received, written))

    def samples(self, token: str) -> list[tuple[int, int, int]]:
        """(seq, received, written) in monotonic ns, oldest first."""
        return list(self._samples.get(token, ()))


SERVER_PATH = ServerPath()


def inject(index_html: str) -> str:
    """viser's page with our script first in <head>, so it runs before viser's own."""
    tag = f"<style>{INJECT_CSS}</style><script>{INJECT_JS}</script>"
    head = index_html.find("<head>")
    if head < 0:
        raise ValueError("viser's page has no <head>: a viser version we do not know")
    at = head + len("<head>")
    return index_html[:at] + tag + index_html[at:]


class _PageCache:
    """The injected page, fetched once: every viser 1.1.1 server serves the same build."""

    def __init__(self) -> None:
        self._lock = asyncio.Lock()
        self.plain: bytes | None = None
        self.gzipped: bytes | None = None

    async def get(self, client: httpx.AsyncClient, port: int) -> tuple[bytes, bytes]:
        async with self._lock:
            if self.plain is None or self.gzipped is None:
                r = await client.get(
                    f"http://{LOOPBACK}:{port}/", headers={"accept-encoding": "identity"}
                )
                r.raise_for_status()
                self.plain = inject(r.text).encode("utf-8")
                self.gzipped = gzip.compress(self.plain, compresslevel=6)
            return self.plain, self.gzipped


def make_view_router(
    port_of: PortLookup,
    prefix: str = "/view",
    *,
    direct: bool = False,
    allow: ViewAllow | None = None,
) -> APIRouter:
    """An APIRouter serving viser's page at `{prefix}/{token}/` and bridging its WebSocket at
    `{prefix}/{token}` to the viser server on 127.0.0.1:`port_of(token)`. With `direct`,
    `{prefix}/{token}/-/upstream` tells nginx on this machine that address instead, so that
    nginx connects the WebSocket to the view server itself (see the module docstring).
    `allow(token, connection)`, if given, must say yes to every request and connection (the
    participant's own page or staff with live rights: server/api/view_access.py); a refusal
    looks like an unknown view."""
    router = APIRouter()
    cache = _PageCache()
    if os.environ.get(SERVER_PATH_ENV, "").lower() in ("1", "true", "yes"):
        SERVER_PATH.enabled = True

    async def lookup(token: str, conn: Any = None) -> int | None:
        port = port_of(token)
        if inspect.isawaitable(port):
            port = await port
        if port is not None and allow is not None:
            ok = allow(token, conn)
            if inspect.isawaitable(ok):
                ok = await ok
            if not ok:
                return None
        return port

    def not_found() -> PlainTextResponse:
        return PlainTextResponse("No such view.", status_code=404)

    if SERVER_PATH.enabled:  # before the page's routes, which would take this path

        @router.get(prefix + "/{token}/-/server-path", include_in_schema=False)
        async def server_path(token: str) -> dict[str, Any]:
            return {"samples": SERVER_PATH.samples(token)}

    @router.get(prefix + "/{token}/-/upstream", include_in_schema=False)
    async def view_upstream(token: str, request: Request) -> Response:
        # nginx's auth_request before the view's WebSocket (deploy/nginx/psnlab.conf.template):
        # 204 and where the view server listens; 404 (not direct, unknown, finished or not
        # allowed to this request, whose cookies nginx passes on): nginx hands the socket to
        # the app, which relays it or refuses it as before.
        port = await lookup(token, request) if direct else None
        if port is None:
            return not_found()
        return Response(status_code=204, headers={UPSTREAM_HEADER: f"{LOOPBACK}:{port}"})

    @router.get(prefix + "/{token}", include_in_schema=False)
    async def view_root(token: str, request: Request) -> Response:
        # Relative addresses and viser's WebSocket URL both need the trailing slash.
        if await lookup(token, request) is None:
            return not_found()
        query = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"{prefix}/{token}/{query}", status_code=307)

    @router.get(prefix + "/{token}/{path:path}", include_in_schema=False)
    async def view_http(token: str, path: str, request: Request) -> Response:
        port = await lookup(token, request)
        if port is None:
            return not_found()
        async with httpx.AsyncClient(timeout=10.0) as client:
            if path in ("", "index.html"):
                plain, gz = await cache.get(client, port)
                wants_gzip = "gzip" in request.headers.get("accept-encoding", "")
                return Response(
                    gz if wants_gzip else plain,
                    media_type="text/html; charset=utf-8",
                    headers={
                        "cache-control": "no-store",
                        **({"content-encoding": "gzip"} if wants_gzip else {}),
                        "vary": "accept-encoding",
                    },
                )
            headers = {
                k: v for k, v in request.headers.items() if k.lower() not in _DROP_REQUEST_HEADERS
            }
            upstream = await client.get(
                f"http://{LOOPBACK}:{port}/{path}", params=request.query_params, headers=headers
            )
            # httpx has already decoded the body; send it as-is with its media type.
            return Response(
                upstream.content,
                status_code=upstream.status_code,
                media_type=upstream.headers.get("content-type"),
            )

    async def view_ws(websocket: WebSocket, token: str) -> None:
        port = await lookup(token, websocket)
        if port is None:
            await websocket.close(code=1008)  # before accept(): the handshake gets a 403
            return
        offered = list(websocket.scope.get("subprotocols") or [])
        try:
            upstream = await ws_connect(
                f"ws://{LOOPBACK}:{port}/",
                subprotocols=offered or None,
                max_size=_MAX_WS_MESSAGE,
                compression=None,
                open_timeout=5.0,
                ping_interval=None,
            )
        except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
            await websocket.close(code=1011)
            return
        await websocket.accept(subprotocol=upstream.subprotocol)
        on_frame = functools.partial(SERVER_PATH.frame, token) if SERVER_PATH.enabled else None
        await _bridge(websocket, upstream, on_frame)

    router.add_api_websocket_route(prefix + "/{token}", view_ws)
    router.add_api_websocket_route(prefix + "/{token}/", view_ws)
    return router


async def _bridge(
    downstream: WebSocket,
    upstream: websockets.asyncio.client.ClientConnection,
    on_frame: Callable[[bytes], None] | None = None,
) -> None:
    """Copy messages both ways until either side closes; then close the other with its code.
    `on_frame(data)` is called after each binary frame is written downstream."""
    close_code, close_reason = 1000, ""

    async def to_upstream() -> None:
        while True:
            message = await downstream.receive()
            if message["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(message.get("code", 1000))
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    async def to_downstream() -> None:
        nonlocal close_code, close_reason
        try:
            async for data in upstream:
                if isinstance(data, bytes):
                    await downstream.send_bytes(data)
                    if on_frame is not None:
                        on_frame(data)
                else:
                    await downstream.send_text(data)
        except websockets.exceptions.ConnectionClosed:
            pass
        if upstream.close_code is not None:
            close_code, close_reason = upstream.close_code, upstream.close_reason or ""

    tasks = [asyncio.create_task(to_upstream()), asyncio.create_task(to_downstream())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        await upstream.close()
        with contextlib.suppress(Exception):
            # 1005/1006 are reserved (never sent on the wire): report them as a going-away.
            code = close_code if close_code not in (1005, 1006) else 1001
            await downstream.close(code=code, reason=close_reason[:120])
