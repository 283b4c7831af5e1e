"""Live parts of the dashboard: the participant table's server-sent events (fed by
`app.state.live.listeners`) and trial replays in 3D (server/stream/replay.py) with the nearest
expert trajectory and the PSN goal drawn in the scene.

A replay is its own viser server (127.0.0.1, free port), reached through the app at
`/admin/replay-view/{token}/` by the same proxy as the participant's view, and only with a
staff session. Replays are few and short-lived: idle ones are stopped after IDLE_S, and at most
MAX_REPLAYS run at once (the oldest makes way)."""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from server.api import errors
from server.api.admin import RowId, for_role, participant_rows
from server.api.auth import READ_ROLES, Reader, require_connection
from server.api.deps import SessionDep
from server.storage import db, repo
from server.storage.models import Participant, Study, Trial
from server.study.hosts import routed_token

log = logging.getLogger(__name__)
router = APIRouter(
    prefix="/api/admin", tags=["admin"], responses=errors(400, 401, 403, 404, 409, 422, 503)
)

SSE_LIFETIME_S = 120.0  # then the browser's EventSource reconnects (server stops never wait)
HEARTBEAT_S = 15.0
IDLE_S = 600.0
MAX_REPLAYS = 4
EXPERT_COLOUR = (250, 170, 30)
PATH_COLOUR = (230, 60, 200)


# -- server-sent events: participant rows as they change --------------------------------------


def _sse(event: str, data: Any) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, default=str)}\n\n".encode()


@router.get(
    "/studies/{study_id}/stream",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
            "description": "server-sent events: `hello`, then `row` and `deleted` (JSON data)",
        }
    },
)
async def participant_stream(study_id: RowId, request: Request, staff: Reader) -> StreamingResponse:
    """`text/event-stream` of `row` events (a participant's table row, whenever its status,
    step, trial or live state changes) and `deleted` events, for one study."""
    live = request.app.state.live
    # Short sessions of its own, not SessionDep: the stream outlives the request's handler
    # and reads each burst of changes in a fresh one.
    with db.session_scope() as s:
        if s.get(Study, study_id) is None:
            raise HTTPException(404, f"no study {study_id}")
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)

    def listener(message: dict[str, Any]) -> None:  # any thread
        def put() -> None:
            if not queue.full():
                queue.put_nowait(message)

        loop.call_soon_threadsafe(put)

    def rows_for(pids: set[int]) -> list[dict[str, Any]]:
        with db.session_scope() as s:
            mine = repo.study_participant_ids(s, study_id, pids)
            rows = participant_rows(s, live, study_id, only=mine) if mine else []
            return [for_role(row, staff) for row in rows]  # no codes to read-only roles

    async def events() -> AsyncIterator[bytes]:
        live.listeners.append(listener)
        try:
            yield b"retry: 1000\n\n" + _sse("hello", {"study_id": study_id})
            end = time.monotonic() + SSE_LIFETIME_S
            while time.monotonic() < end:
                try:
                    msg = await asyncio.wait_for(queue.get(), timeout=HEARTBEAT_S)
                except TimeoutError:
                    yield b": heartbeat\n\n"
                    continue
                batch = [msg]
                await asyncio.sleep(0.05)  # coalesce a burst into one query
                while not queue.empty():
                    batch.append(queue.get_nowait())
                deleted = [
                    m for m in batch if m.get("type") == "deleted" and m.get("study_id") == study_id
                ]
                pids = {
                    m["participant_id"]
                    for m in batch
                    if isinstance(m.get("participant_id"), int) and m.get("type") != "deleted"
                }
                for m in deleted:
                    yield _sse("deleted", {"id": m["participant_id"]})
                if pids:
                    for row in await run_in_threadpool(rows_for, pids):
                        yield _sse("row", row)
        finally:
            if listener in live.listeners:
                live.listeners.remove(listener)

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


# -- replays -----------------------------------------------------------------------------------


@dataclass
class ReplaySession:
    token: str
    trial_id: int
    host: Any  # ViserHost
    replay: Any  # server.stream.replay.Replay
    expert_index: int | None
    t0: float  # the first and last sample's trial time
    t1: float
    used: float = field(default_factory=time.monotonic)
    decisions: list[dict[str, Any]] = field(default_factory=list)  # PSN, in tick order


class Replays:
    """The running replays of one app, by view token."""

    def __init__(self) -> None:
        self._by_token: dict[str, ReplaySession] = {}
        self._lock = threading.Lock()

    def port_of(self, token: str) -> int | None:
        r = self._by_token.get(token)
        if r is None:
            return None
        r.used = time.monotonic()
        return r.host.port

    def get(self, token: str) -> ReplaySession:
        r = self._by_token.get(token)
        if r is None:
            raise HTTPException(404, "no such replay (it may have expired): open it again")
        r.used = time.monotonic()
        return r

    def _reap(self) -> None:
        now = time.monotonic()
        live = sorted(self._by_token.values(), key=lambda r: r.used)
        for i, r in enumerate(live):
            if now - r.used > IDLE_S or len(live) - i >= MAX_REPLAYS:
                self.stop(r.token)

    def stop(self, token: str) -> None:
        r = self._by_token.pop(token, None)
        if r is not None:
            r.replay.stop()
            r.host.stop()

    def open(self, trial_id: int) -> ReplaySession:
        """Start a replay of a trial from its logged samples (blocking: run off the loop)."""
        from server.sim import make_task
        from server.stream.replay import Replay
        from server.stream.scene import ParticipantScene
        from server.stream.viser_host import ViserHost

        # its own session, closed before the replay's viser server starts (run off the loop)
        with db.session_scope() as s:
            t = s.get(Trial, trial_id)
            if t is None:
                raise HTTPException(404, f"no trial {trial_id}")
            if t.status == "running":
                raise HTTPException(409, "this trial is still running: watch it live instead")
            st = s.get_one(Study, t.study_id)
            code = s.get_one(Participant, t.participant_id).code
            task_kwargs = repo.study_protocol(st).task_kwargs()
            samples = repo.samples_frame(s, [trial_id])
            decisions = repo.psn_decisions(s, trial_id)
        if len(samples) < 2:
            raise HTTPException(409, "this trial has no logged samples to replay")
        task = make_task(st.task, **task_kwargs)
        with self._lock:
            self._reap()
        host = ViserHost(label=f"psnlab-replay-{trial_id}")
        try:
            scene = ParticipantScene(host.server, task.geometry(), show_goal=True)
            expert = _draw_overlays(host.server, task, samples)
            replay = Replay(scene, samples)
            replay.start()
        except BaseException:
            host.stop()
            raise
        t = samples["t"].to_numpy(float)
        # the token routes like the participant's requests (behind a proxy: to one host)
        r = ReplaySession(
            routed_token(code),
            trial_id,
            host,
            replay,
            expert,
            float(t[0]),
            float(t[-1]),
            decisions=decisions,
        )
        with self._lock:
            self._by_token[r.token] = r
        return r

    def stop_trials(self, trial_ids: set[int]) -> None:
        """Stop the replays of these trials (deleted: nothing of them may be shown; another
        host's replay of them ends with its idle timeout, its samples gone)."""
        for token, r in list(self._by_token.items()):
            if r.trial_id in trial_ids:
                self.stop(token)

    def shutdown(self) -> None:
        for token in list(self._by_token):
            self.stop(token)


def _segments(x: np.ndarray, y: np.ndarray, z: float, every: int = 1) -> np.ndarray:
    p = np.column_stack((x[::every], y[::every], np.full(len(x[::every]), z)))
    return np.stack((p[:-1], p[1:]), axis=1)


def _draw_overlays(server: Any, task: Any, samples: Any) -> int | None:
    """The nearest expert's racing line (metrics.dtw_to_experts picks it, as for the trial's
    DTW metric) and the participant's own path, under /world so that they move with it."""
    x, y = samples["x"].to_numpy(float), samples["y"].to_numpy(float)
    server.scene.add_line_segments(
        "/world/replay_path", _segments(x, y, 0.06, every=3), PATH_COLOUR, thickness=0.12
    )
    experts = getattr(task, "expert_trajectories", None)
    if not experts:
        return None  # parking has no stored expert trajectory; the spot is drawn by the scene
    from server.sim.metrics import dtw_to_experts

    _, k = dtw_to_experts(x, y, experts)
    e = np.asarray(experts[k], dtype=float)
    server.scene.add_line_segments(
        "/world/expert_path", _segments(e[:, 1], e[:, 2], 0.05), EXPERT_COLOUR, thickness=0.25
    )
    return int(k)


def replays_of(request: Request) -> Replays:
    app = request.app
    if not hasattr(app.state, "replays"):
        app.state.replays = Replays()
    return app.state.replays


def _state(r: ReplaySession) -> dict[str, Any]:
    """The replay's state; `decision` is the PSN decision in effect at the shown time (None
    before the first or without PSN), its `t` from the replay's start like the state's."""
    from server.stream.replay import decision_at

    rp = r.replay
    d = decision_at(r.decisions, rp.t)
    return {
        "token": r.token,
        "trial_id": r.trial_id,
        "url": f"/admin/replay-view/{r.token}/",
        "t": rp.t - r.t0,
        "duration": rp.duration,
        "playing": rp.playing,
        "speed": rp.speed,
        "expert_index": r.expert_index,
        "decision": None if d is None else {**d, "t": d["t"] - r.t0},
        "decisions": len(r.decisions),
    }


class ReplayState(BaseModel):
    token: str
    trial_id: int
    url: str = Field(description="the replay's 3D view")
    t: float = Field(description="seconds from the replay's start")
    duration: float
    playing: bool
    speed: float
    expert_index: int | None = Field(description="the nearest expert trajectory (racing)")
    decision: dict[str, Any] | None = Field(description="the PSN decision in effect at `t`")
    decisions: int = Field(description="PSN decisions of the trial")


class ReplayClosed(BaseModel):
    closed: bool


@router.post("/trials/{trial_id}/replay", response_model=ReplayState)
async def open_replay(
    trial_id: RowId, request: Request, staff: Reader, s: SessionDep
) -> dict[str, Any]:
    """Open a 3D replay of a finished trial; returns its view URL and state."""
    r = await run_in_threadpool(replays_of(request).open, trial_id)
    t = s.get_one(Trial, trial_id)
    repo.log_event(
        s,
        staff.actor,
        "trial.replayed",
        study_id=t.study_id,
        participant_id=t.participant_id,
        trial_id=trial_id,
    )
    return _state(r)


@router.get("/replays/{token}", response_model=ReplayState)
def replay_state(token: str, request: Request, staff: Reader) -> dict[str, Any]:
    return _state(replays_of(request).get(token))


class ReplayCommand(BaseModel):
    action: str = Field(..., pattern="^(play|pause|seek|speed|close)$")
    value: float | None = Field(None, ge=0.0, le=3600.0)


@router.post("/replays/{token}", response_model=ReplayState | ReplayClosed)
def replay_command(
    token: str, body: ReplayCommand, request: Request, staff: Reader
) -> dict[str, Any]:
    """play | pause | seek (value = seconds from the start) | speed (value in (0, 16]) | close."""
    reg = replays_of(request)
    r = reg.get(token)
    rp = r.replay
    if body.action == "play":
        if rp.t >= r.t1:  # at the end: play from the start
            rp.seek(r.t0)
        rp.play()
    elif body.action == "pause":
        rp.pause()
    elif body.action == "seek":
        if body.value is None:
            raise HTTPException(422, "seek needs a value (seconds)")
        rp.seek(r.t0 + body.value)
    elif body.action == "speed":
        try:
            rp.set_speed(body.value or 0.0)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
    else:
        reg.stop(token)
        return {"closed": True}
    return _state(r)


def make_replay_view_router(app: Any) -> APIRouter:
    """The proxy to replays' viser servers, behind a staff session."""
    from server.stream.proxy import make_view_router

    def port_of(token: str) -> int | None:
        reg = getattr(app.state, "replays", None)
        return reg.port_of(token) if reg else None

    outer = APIRouter(dependencies=[Depends(require_connection(READ_ROLES))])
    outer.include_router(make_view_router(port_of, prefix="/admin/replay-view"))
    return outer
