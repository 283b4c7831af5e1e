"""The participant's API: the page at /p/{code}, its JSON state and steps, and the control
WebSocket. A participant's code reaches only that participant; an unknown code gets a 404."""

from __future__ import annotations

import asyncio
import html
import json
import logging
import math
import time
from collections.abc import Callable, Coroutine
from contextlib import AsyncExitStack
from typing import Any

import msgspec
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, Field

from server.api import errors, view_access
from server.api.deps import SessionDep
from server.api.limits import retry_after
from server.config import ROOT
from server.storage import db, repo
from server.storage.models import Participant, Trial
from server.study import client_conditions as cc
from server.study import (
    client_record,
    engine,
    panel,
    recruitment,
    reminders,
    sessions,
    step_payloads,
    withdrawal,
)
from server.study.hosts import RunningElsewhere
from server.study.live import Live, TrialStartError, WorkersBusy

log = logging.getLogger(__name__)
PAGE = ROOT / "web" / "participant" / "index.html"
RETRY_AFTER_S = 2
SAVING = "The study server cannot save right now. Please wait: this page tries again by itself."
SAVING_PAGE = (
    '<!doctype html><html lang="en"><head><meta charset="utf-8">'
    f'<meta http-equiv="refresh" content="{RETRY_AFTER_S * 2}">'
    '<title>Saving…</title><link rel="stylesheet" href="/static/css/site.css">'
    '</head><body><main class="card"><h1>Saving… reconnecting to the study server'
    f"</h1><p>{SAVING}</p></main></body></html>"
)


def _store_unavailable(request: Request, route: str, exc: BaseException | None) -> Response:
    if exc is not None:
        log.warning(
            "store unavailable", extra={"fields": {"route": route, "error": db.reason(exc)}}
        )
    headers = {"Retry-After": str(RETRY_AFTER_S)}
    if not request.url.path.startswith("/api/"):
        return HTMLResponse(SAVING_PAGE, status_code=503, headers=headers)
    return JSONResponse({"detail": SAVING}, status_code=503, headers=headers)


FUNCTION_STACK = "fastapi_function_astack"  # FastAPI's exit stack of scope="function" deps


class StoreRoute(APIRoute):
    """A store that cannot read or write (`db.unavailable`), or a write of this participant
    still held (a trial's end, `live.outbox`), answers 503 with Retry-After, never 500: the
    page says it is saving and asks again.

    The route's function-scoped dependencies (`SessionDep`, server/api/deps.py) finish inside
    this guard: a handler's error rolls the session back before the guard answers, and a
    commit that fails answers 503 too. FastAPI keeps them on the request's
    `fastapi_function_astack` and closes it after the route handler returns; this route gives
    them a stack of its own, closed within the `try`
    (tests/integration/test_session_dep.py checks both)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # every such route may answer these: the body limit and the link's rate limit
        for status, spec in errors(413, 429).items():
            self.responses.setdefault(status, spec)

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            code = request.path_params.get("code")
            live = getattr(request.app.state, "live", None)
            if code and request.method == "POST" and (limited := _write_limited(request, code)):
                return limited
            if (
                code
                and live is not None
                and request.url.path.startswith("/api/")
                and live.outbox.held(code)
            ):
                if not await asyncio.to_thread(live.outbox.wait_idle, code, 1.0):
                    return _store_unavailable(request, self.path, None)
            outer = request.scope.get(FUNCTION_STACK)
            try:
                async with AsyncExitStack() as stack:
                    request.scope[FUNCTION_STACK] = stack
                    response = await handler(request)
                _set_view_cookie(request, response)
                return response
            except Exception as exc:
                if not db.unavailable(exc):
                    raise
                return _store_unavailable(request, self.path, exc)
            finally:
                request.scope[FUNCTION_STACK] = outer

        return route


def _write_limited(request: Request, code: str) -> Response | None:
    """429 with Retry-After once this link has sent more changing requests than
    `participant_writes_per_min` allows (server/api/limits.py); None: go on."""
    limits = getattr(request.app.state, "limits", None)
    wait = limits.participant_writes.take(code) if limits is not None else 0.0
    if not wait:
        return None
    after = retry_after(wait)
    return JSONResponse(
        {"detail": f"too many requests from this page: try again in {after} s"},
        status_code=429,
        headers={"Retry-After": str(after)},
    )


VIEW_COOKIE = view_access.COOKIE


def _set_view_cookie(request: Request, response: Response) -> None:
    """The participant's own 3D view answers only to this page (server/api/view_access.py):
    an answer that gave the page its view URL carries the view's key, as an HttpOnly cookie
    for that view's path only."""
    view = getattr(request.state, "view_cookie", None)
    if view is not None:
        path, key = view
        response.set_cookie(
            VIEW_COOKIE,
            key,
            path=path,
            httponly=True,
            samesite="strict",
            secure=_live(request).settings.secure_cookies,
        )


router = APIRouter(
    tags=["participant"],
    responses=errors(403, 404, 409, 410, 413, 422, 429, 503),
    route_class=StoreRoute,
)


def _plain_page(heading: str, text: str) -> str:
    return (
        '<!doctype html><html lang="en"><head><meta charset="utf-8">'
        f'<title>{heading}</title><link rel="stylesheet" href="/static/css/site.css">'
        f'</head><body><main class="card"><h1>{heading}</h1><p>{text}</p></main>'
        "</body></html>"
    )


NOT_FOUND = _plain_page(
    "This link is not valid",
    "Please check the link you were given, or contact the researcher who sent it.",
)
CLOSED = _plain_page(
    "This study is not recruiting",
    "Recruitment for this study has closed. Thank you for your interest.",
)

MAX_MESSAGE = 1024  # bytes of one control message
MAX_RATE = 240  # control messages per second per connection; the rest are dropped
STATUS_HZ = 20
_JSON = msgspec.json.Encoder()


def encode_json(message: dict[str, Any]) -> str:
    """A socket message as JSON text: msgspec's encoder (a tenth of json.dumps' time on a status,
    which the app sends 20 times a second per participant) writes a NaN or an infinity as null,
    where json.dumps would write `NaN`, which the page's JSON.parse rejects."""
    return _JSON.encode(message).decode()


def _live(request: Request | WebSocket) -> Live:
    return request.app.state.live


def _usable(session: Any, code: str) -> tuple[Participant | None, str | None]:
    """The participant of a link, or why the link cannot be used."""
    p = repo.participant_by_code(session, code)
    if p is None:
        return None, "unknown"
    if p.status == "invited" and p.study.status == "closed":
        return None, "closed"  # unused links stop working when recruitment closes
    return p, None


def _lookup(session: Any, code: str) -> Participant:
    p, why = _usable(session, code)
    if p is None:
        if why == "closed":
            raise HTTPException(410, "this study is no longer recruiting")
        raise HTTPException(404, "unknown participant link")
    return p


def _view(request: Request, session: Any, p: Participant) -> dict[str, Any]:
    live = _live(request)
    ctx = engine.context(session, p)
    if p.status == "withdrawn":  # the session is over: the final message, no worker
        urls = recruitment.final_urls(ctx.protocol.recruitment, p)
        urls.update(sessions.return_url(session, ctx))  # a later session's own, if it has one
        return withdrawal.final_view(p, ctx.protocol.withdrawal.message, urls)
    s = live.session(p, ctx.protocol.task, ctx.protocol.task_kwargs())
    running = s.running
    out = engine.view(session, ctx, live=running)
    if out["step"] in ("instructions", "controls") or out["step"].startswith("trial:"):
        live.warm(s)
    out["view_url"] = f"/view/{s.view_token}/" if live.with_view else None
    if live.with_view:  # the cookie that opens that view to this page (StoreRoute sets it)
        request.state.view_cookie = (f"/view/{s.view_token}", s.view_key)
    out["paused_by_experimenter"] = s.paused_by_experimenter
    out["excluded"] = p.excluded
    out.update(client_record.participant_view(ctx.protocol.system_check, p))
    out["show_nudge_target"] = ctx.protocol.show_nudge_target  # the page explains the pole
    out.update(recruitment.final_urls(ctx.protocol.recruitment, p))  # the panel's end URLs
    out.update(sessions.panel_urls(session, ctx))  # per-session panel ends (studies over days)
    out.update(reminders.participant_view(session, ctx))  # the return page's address field
    out["withdrawal_data"] = ctx.protocol.withdrawal.data  # what withdrawing does (the dialog)
    return out


def _step_conflict(request: Request, session: Any, p: Participant, step: str) -> JSONResponse:
    """409 with the participant's state: the page follows the server to its current step."""
    return JSONResponse(
        {"detail": f"the current step is {step}", "state": _view(request, session, p)},
        status_code=409,
    )


def _announce(request: Request, pid: int, out: dict[str, Any]) -> None:
    """Tell the dashboards that a participant's step or status may have changed."""
    _live(request).broadcast(
        {"type": "participant", "participant_id": pid, "step": out["step"], "status": out["status"]}
    )


@router.get("/p/{code}", response_class=HTMLResponse, include_in_schema=False)
def participant_page(code: str, request: Request, session: SessionDep) -> Any:
    p, why = _usable(session, code)
    if p is None:
        return HTMLResponse(
            CLOSED if why == "closed" else NOT_FOUND,
            status_code=410 if why == "closed" else 404,
        )
    try:  # a per-participant link with a panel's parameters: kept, then a plain address
        moved = panel.take_link_ids(
            session, p, request.url.path, request.query_params.multi_items()
        )
    except recruitment.RecruitmentError as exc:
        return HTMLResponse(
            _plain_page("This link is not complete", html.escape(str(exc))), status_code=400
        )
    if moved is not None:  # a return through a per-participant link: kept for its session
        rec = repo.study_protocol(p.study).recruitment
        if rec is not None:
            sessions.note_panel_visit(session, p, rec.parse(request.query_params.multi_items()))
        return RedirectResponse(moved, status_code=303)
    return FileResponse(PAGE, headers={"Cache-Control": "no-store"})


class ParticipantView(BaseModel):
    """What the participant page shows: the fields every view has, and those of the current
    step (consent text, trial, questionnaire items, debrief, panel end URLs, ...)."""

    model_config = ConfigDict(extra="allow")

    step: str = Field(description="consent | instructions | controls | trial:K | ... | withdrawn")
    step_index: int
    n_steps: int
    status: str = Field(description="the participant's status")
    task: str
    study: str = Field(description="the study's name")
    paused_by_experimenter: bool


class ClientStored(BaseModel):
    trial_id: int
    stored: bool = Field(description="whether this report was kept")


@router.get("/api/p/{code}", response_model=ParticipantView)
def get_state(code: str, request: Request, session: SessionDep) -> dict[str, Any]:
    """Where the participant is, and what the page shows."""
    p = _lookup(session, code)
    if p.status != "withdrawn":  # a withdrawal's row stays as it was left (a tombstone)
        repo.touch(p, _live(request).host_name)
    return _view(request, session, p)


class StepBody(BaseModel):
    payload: dict[str, Any] = Field(default_factory=dict)


@router.post("/api/p/{code}/steps/{step}", response_model=ParticipantView)
def complete_step(
    code: str, step: str, body: StepBody, request: Request, session: SessionDep
) -> Any:
    """Complete the current step (consent, instructions, controls, questionnaire)."""
    p = _lookup(session, code)
    ctx = engine.context(session, p)
    try:  # the step's schema first: nothing beyond it reaches the engine or the audit log
        payload = step_payloads.check(step, body.payload)
    except step_payloads.BadPayload as exc:
        raise HTTPException(422, str(exc)) from None
    try:
        engine.complete_step(session, ctx, step, payload)
    except engine.StepConflict:
        return _step_conflict(request, session, p, ctx.step)
    except engine.BadAnswer as exc:
        raise HTTPException(422, str(exc)) from None
    session.flush()
    out = _view(request, session, p)
    session.commit()  # stored before the dashboards hear of it (they read it back at once)
    _announce(request, p.id, out)
    return out


@router.post("/api/p/{code}/system-check", response_model=ParticipantView)
def system_check(code: str, body: dict[str, Any], request: Request, session: SessionDep) -> Any:
    """The page's system check (web/static/js/system-check.js), during consent: stored with the
    participant and held to the protocol's `system_check` thresholds; below them the protocol
    either screens the participant out or lets them go on, flagged. Answers with the view."""
    p = _lookup(session, code)
    ctx = engine.context(session, p)
    if ctx.step != "consent" or p.status == "withdrawn":
        return _step_conflict(request, session, p, ctx.step)
    try:
        most = _live(request).settings.system_checks_max
        client_record.record_system_check(session, p, ctx.protocol.system_check, body, most=most)
    except client_record.TooManyChecks as exc:
        raise HTTPException(429, str(exc)) from None
    except client_record.CheckConflict as exc:
        raise HTTPException(409, str(exc)) from None
    except cc.BadReport as exc:
        raise HTTPException(422, f"system check: {exc}") from None
    session.flush()
    out = _view(request, session, p)
    session.commit()  # stored before the dashboards hear of it (they read it back at once)
    _announce(request, p.id, out)
    return out


@router.post("/api/p/{code}/trials/{trial_id}/client", response_model=ClientStored)
def trial_client(
    code: str, trial_id: int, body: dict[str, Any], session: SessionDep
) -> dict[str, Any]:
    """A trial's client conditions (web/static/js/client-conditions.js), sent by the page at
    the trial's end, or what it had measured when it left (a reload). A complete report is
    never replaced by a partial one; `stored` says whether this one was kept."""
    p = _lookup(session, code)
    trial = session.get(Trial, trial_id)
    if trial is None or trial.participant_id != p.id:
        raise HTTPException(404, "no such trial of this participant")
    try:
        stored = client_record.record_client(session, trial, body)
    except cc.BadReport as exc:
        raise HTTPException(422, f"client conditions: {exc}") from None
    return {"trial_id": trial_id, "stored": stored is not None}


class TrialBody(BaseModel):
    time_scale: float = Field(1.0, ge=1.0, le=50.0, description="bots only: faster than real")


@router.post("/api/p/{code}/trial", response_model=ParticipantView)
def start_trial(code: str, request: Request, body: TrialBody | None = None) -> Any:
    """Start (or, after an interruption, restart) the current trial."""
    live = _live(request)
    # Two short sessions around the start, not SessionDep: live.start_trial commits the
    # trial's row in its own and waits for a worker, with no connection of ours held.
    with db.session_scope() as session:
        p = _lookup(session, code)
        ctx = engine.context(session, p)
        if ctx.trial_spec() is None:
            raise HTTPException(409, f"the current step is {ctx.step}, not a trial")
        if p.excluded or p.status == "withdrawn":
            raise HTTPException(409, "this participation has been ended by the experimenter")
        s = live.session(p, ctx.protocol.task, ctx.protocol.task_kwargs())
        scale = body.time_scale if body else 1.0
        if scale != 1.0 and not (p.is_bot and live.settings.allow_bot_time_scale):
            raise HTTPException(403, "only bot sessions may change the time scale")
        s.time_scale = scale
        pid = p.id
    try:
        live.start_trial(pid)
    except (WorkersBusy, RunningElsewhere) as exc:  # the page says so, asks again later
        return JSONResponse(
            {"detail": str(exc), "busy": True, "retry_after": exc.retry_after},
            status_code=503,
            headers={"Retry-After": str(exc.retry_after)},
        )
    except TrialStartError as exc:
        raise HTTPException(
            503, f"The trial could not start: {exc}. Please tell the researcher."
        ) from None
    with db.session_scope() as session:
        return _view(request, session, session.get_one(Participant, pid))


def parse_control(raw: str | bytes | None) -> dict[str, Any]:
    """Validate one control message; raise ValueError with a reason people can read."""
    if raw is None:
        raise ValueError("not JSON")
    if len(raw) > MAX_MESSAGE:
        raise ValueError(f"message over {MAX_MESSAGE} bytes")
    try:
        msg = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise ValueError("not JSON") from None
    if not isinstance(msg, dict):
        raise ValueError("a message is a JSON object")
    kind = msg.get("type", "control")
    if kind == "ping":
        return {"type": "ping", "id": msg.get("id") if isinstance(msg.get("id"), int) else None}
    if kind == "heartbeat":  # the page, every 250 ms and at once when its tab changes
        flags = {
            k: msg.get(k, d)
            for k, d in (("visible", True), ("focused", True), ("responsive", True), ("view", None))
        }
        if not all(isinstance(v, bool) or (k == "view" and v is None) for k, v in flags.items()):
            raise ValueError(
                "visible, focused, responsive (and view, if given) must be true or false"
            )
        return {
            "type": "heartbeat",
            "visible": flags["visible"] and flags["focused"],
            "responsive": flags["responsive"],
            "view": flags["view"],
        }
    if kind != "control":
        raise ValueError(f"unknown message type {str(kind)[:20]!r}")
    seq = msg.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**53:
        raise ValueError("seq must be a non-negative integer")
    out: dict[str, Any] = {"type": "control", "seq": seq}
    for key, lo, hi in (("steer", -1.0, 1.0), ("throttle", 0.0, 1.0), ("brake", 0.0, 1.0)):
        v = msg.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{key} must be a finite number")
        out[key] = min(max(float(v), lo), hi)  # clamp to the control's range
    return out


@router.websocket("/ws/p/{code}")
async def control_socket(websocket: WebSocket, code: str) -> None:
    """Controls in ({seq, t, steer, throttle, brake} at 60 Hz), the page's heartbeat
    ({visible, focused, responsive, view}); status and events out. `?view=1`: this page shows
    the 3D view, so a held trial resumes only once its heartbeat says the view shows poses."""
    live = _live(websocket)
    with db.session_scope() as session:
        p = repo.participant_by_code(session, code)
        if p is None:
            await websocket.close(code=4404, reason="unknown participant link")
            return
        ctx = engine.context(session, p)
        s = live.session(p, ctx.protocol.task, ctx.protocol.task_kwargs())
    await websocket.accept()
    loop = asyncio.get_running_loop()
    outbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=256)

    def notify(message: dict[str, Any]) -> None:  # called from any thread
        def put() -> None:
            if not outbox.full():
                outbox.put_nowait(message)

        loop.call_soon_threadsafe(put)

    connection = live.connect(
        s, notify, websocket.query_params.get("view") == "1" and live.with_view
    )
    sender = asyncio.create_task(_send_loop(websocket, live, s, outbox))
    from server.stream.proxy import SERVER_PATH  # control -> pose written (psnlab bench e2e)

    window, count, dropped, rejected = time.monotonic(), 0, 0, 0
    try:
        while True:
            raw = await websocket.receive()
            if raw["type"] == "websocket.disconnect":
                break
            data = raw.get("text") if raw.get("text") is not None else raw.get("bytes") or b""
            now = time.monotonic()
            if now - window >= 1.0:
                if dropped:
                    notify({"type": "error", "message": f"too many messages: {dropped} dropped"})
                window, count, dropped = now, 0, 0
            count += 1
            if count > MAX_RATE:
                dropped += 1
                continue
            live.heard(s, connection, now)  # anything it sends says the page is there
            try:
                msg = parse_control(data)
            except ValueError as exc:
                rejected += 1
                if rejected <= 20 or rejected % 1000 == 0:
                    notify({"type": "error", "message": f"control rejected: {exc}"})
                continue
            if msg["type"] == "ping":
                notify({"type": "pong", "id": msg["id"], "server_time": time.time()})
                continue
            if msg["type"] == "heartbeat":
                live.page_state(s, connection, msg["visible"], msg["view"], msg["responsive"])
                continue
            try:  # a host never raises here; a bug in one must not close the socket
                if live.control(
                    s, connection, msg["seq"], msg["steer"], msg["throttle"], msg["brake"]
                ):
                    SERVER_PATH.control(s.view_token, msg["seq"], now)  # bench timing
            except Exception:
                log.exception("control not delivered")
    except WebSocketDisconnect:
        pass
    finally:
        sender.cancel()
        live.disconnect(s, connection)


async def _send_loop(
    ws: WebSocket, live: Live, s: Any, outbox: asyncio.Queue[dict[str, Any]]
) -> None:
    """Events from `outbox` the moment they arrive, and the trial's status on its own beat
    (`_status_beat`). Two plain loops: one loop waiting on `wait_for(outbox.get(), period)`
    made and cancelled a task at every beat, 20 times a second per participant."""
    beat = asyncio.create_task(_status_beat(ws, live, s))
    try:
        while True:
            msg = await outbox.get()
            await ws.send_text(encode_json(msg))
            if msg["type"] == "taken_over":
                await ws.close(code=4409, reason="taken over by another tab")
                return
    except (asyncio.CancelledError, RuntimeError, WebSocketDisconnect):
        return
    except Exception:
        log.exception("event sender failed")
    finally:
        beat.cancel()


async def _status_beat(ws: WebSocket, live: Live, s: Any) -> None:
    try:
        while True:
            await asyncio.sleep(1.0 / (STATUS_HZ * s.time_scale))  # 20 Hz of simulated time
            msg = live.status_message(s)
            if msg is not None:
                await ws.send_text(encode_json(msg))
    except (asyncio.CancelledError, RuntimeError, WebSocketDisconnect):
        return
    except Exception:
        log.exception("status sender failed")
