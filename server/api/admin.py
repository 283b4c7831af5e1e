"""The experimenter's JSON API under /api/admin: studies, links, participants, interventions,
audit log, exports and accounts. Every route needs a staff session (server/api/auth.py); every
state-changing route needs the session's CSRF token and the experimenter or admin role; each
intervention carries a reason and is written to the audit log. The interventions themselves
(and how they meet a trial's own end) are server/study/interventions.py; the queries are
server/storage/repo.py: this module parses, authorises, calls and shapes the answer."""

from __future__ import annotations

import csv
import datetime as dt
import errno
import hashlib
import io
import re
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, HTTPException, Query, Request, Response, UploadFile
from fastapi import Path as FastPath
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from server.api import errors, idempotency
from server.api.auth import RUN_ROLES, AdminOnly, Reader, Runner, Staff, end_sessions
from server.api.deps import SessionDep
from server.api.idempotency import IdempotencyKey
from server.config import get_settings
from server.security import hash_password, new_password
from server.storage import db, repo
from server.storage.models import ROLES, Experimenter, Participant, Study, Trial
from server.study import estimators, interventions
from server.study.hosts import route_key
from server.study.live import Live
from server.study.plan import steps
from server.study.protocol import MAX_PROTOCOL_BYTES, ProtocolError, parse_protocol

router = APIRouter(
    prefix="/api/admin", tags=["admin"], responses=errors(400, 401, 403, 404, 409, 413, 422)
)

MAX_LINKS = 500
MAX_ID = 2**31 - 1  # ids are 32-bit integers on PostgreSQL: larger ones cannot exist
RowId = Annotated[int, FastPath(ge=1, le=MAX_ID)]
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
LIVE_ROLES = RUN_ROLES  # who may watch a participant's 3D view (server/api/view_access.py)


def clean_text(value: str) -> str:
    """Text as people typed it, without control characters (PostgreSQL refuses NUL)."""
    return _CONTROL.sub("", value).strip()


Clean = Annotated[str, AfterValidator(clean_text)]
SUMMARY_METRICS = ("lap_time_s", "dtw", "collisions", "parking_time_s", "success", "jerk")


def _live(request: Request) -> Live:
    return request.app.state.live


class Reason(BaseModel):
    reason: Clean = Field(
        ..., min_length=1, max_length=500, description="Why: written to the audit log."
    )


def _reason(body: Reason) -> str:
    r = body.reason.strip()
    if not r:
        raise HTTPException(422, "give a reason")
    return r


def _study(session: Any, study_id: int) -> Study:
    st = session.get(Study, study_id)
    if st is None:
        raise HTTPException(404, f"no study {study_id}")
    return st


def _participant(session: Any, pid: int) -> Participant:
    p = session.get(Participant, pid)
    if p is None:
        raise HTTPException(404, f"no participant {pid}")
    return p


def iso(t: dt.datetime | None) -> str | None:
    """ISO 8601 with the zone (SQLite hands back naive UTC datetimes)."""
    if t is None:
        return None
    return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)).isoformat()


def link(code: str) -> str:
    return f"{get_settings().base_url()}/p/{code}"


def open_link(st: Study) -> dict[str, Any] | None:
    """The study's open link for its recruitment panel (server/api/recruitment.py) and the
    query parameters the panel must append (Prolific and MTurk add theirs themselves; a SONA
    link is written with `?id=%SURVEY_CODE%`)."""
    rec = (st.protocol or {}).get("recruitment")
    if not rec or not st.link_token:
        return None
    return {
        "url": f"{get_settings().base_url()}/s/{st.link_token}",
        "panel": rec["panel"],
        "params": rec.get("params") or [],
        "id_param": rec.get("id_param"),
    }


# -- studies -----------------------------------------------------------------------------------


class StudySummary(BaseModel):
    id: int
    name: str
    task: str
    status: str = Field(description="open | closed")
    created_at: str | None
    protocol_hash: str = Field(description="sha256 of the protocol file")
    conditions: list[str]
    participants: int
    by_status: dict[str, int] = Field(description="participants by status")


class OpenLink(BaseModel):
    url: str
    panel: str
    params: list[Any] = Field(description="query parameters the panel must append")
    id_param: str | None


class StudyDetail(StudySummary):
    protocol: dict[str, Any] = Field(description="the validated protocol")
    protocol_yaml: str = Field(description="the protocol file as given")
    seed: int
    open_link: OpenLink | None


class NewLink(BaseModel):
    id: int
    code: str
    condition: str | None
    link: str


def study_summary(session: Any, st: Study) -> dict[str, Any]:
    counts = repo.participant_counts(session, st.id)
    return {
        "id": st.id,
        "name": st.name,
        "task": st.task,
        "status": st.status,
        "created_at": iso(st.created_at),
        "protocol_hash": st.protocol_hash,
        "conditions": st.protocol.get("conditions", []),
        "participants": sum(counts.values()),
        "by_status": counts,
    }


@router.get("/studies", response_model=list[StudySummary])
def list_studies(staff: Reader, s: SessionDep) -> list[dict[str, Any]]:
    return [study_summary(s, st) for st in repo.studies(s)]


def create_study_from_upload(
    staff: Staff, filename: str, data: bytes, name: str | None, estimator: str | None = None
) -> int:
    """Validate and store an uploaded protocol; ProtocolError names field and problem.
    `estimator` (the dashboard's choice: a version, a hash prefix or `default`; empty = the
    protocol's) replaces the protocol's estimator of each assisted mode."""
    if len(data) > MAX_PROTOCOL_BYTES:
        raise ProtocolError(f"{filename}: the file is over {MAX_PROTOCOL_BYTES // 1024} KB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{filename}: not a UTF-8 text file") from None
    model = parse_protocol(text, filename or "<upload>")
    # its own session: the idempotency layer remembers the id only once it is committed
    try:
        with db.session_scope() as s:
            st = estimators.create_study(
                s,
                model,
                text,
                name=clean_text(name or "")[:200] or None,
                actor=staff.actor,
                estimator=clean_text(estimator or "") or None,
            )
            return st.id
    except estimators.EstimatorError as exc:  # nothing was written
        raise ProtocolError(f"{filename or '<upload>'}: {exc}") from None


def upload_fingerprint(
    filename: str, data: bytes, name: str | None, estimator: str | None = None
) -> str:
    """What makes two study uploads the same request (server/api/idempotency.py)."""
    return f"study:{hashlib.sha256(data).hexdigest()}:{filename}:{name or ''}:{estimator or ''}"


def _replayed(response: Response, replayed: bool) -> None:
    if replayed:
        response.headers[idempotency.REPLAYED_HEADER] = "true"


class StudyCreated(BaseModel):
    id: int = Field(description="the new study's id (a repeat with the same key: the first's)")


@router.post("/studies", status_code=201, response_model=StudyCreated)
async def create_study(
    staff: Runner,
    request: Request,
    protocol: Annotated[UploadFile, File(description="protocol YAML")],
    name: Annotated[str | None, Form(max_length=200)] = None,
    estimator: Annotated[
        str | None,
        Form(
            max_length=80,
            description="the phi_zpd estimator of its assisted modes instead of the "
            "protocol's: a version, a hash prefix or `default` (empty: the protocol's)",
        ),
    ] = None,
    key: IdempotencyKey = None,
) -> JSONResponse:
    """Create a study from a protocol file; 422 with the validation errors if it is invalid
    (an unknown estimator, or one of another task or feature set, among them). With an
    `Idempotency-Key`, a repeat creates nothing and answers the first study's id."""
    data = await protocol.read(MAX_PROTOCOL_BYTES + 1)
    filename = protocol.filename or "protocol.yaml"
    try:
        sid, replayed = await run_in_threadpool(
            idempotency.store(request).run,
            staff.id,
            key,
            upload_fingerprint(filename, data, name, estimator),
            lambda: create_study_from_upload(staff, filename, data, name, estimator),
        )
    except ProtocolError as exc:
        return JSONResponse(
            {"detail": "invalid protocol", "errors": str(exc).splitlines()}, status_code=422
        )
    res = JSONResponse({"id": sid}, status_code=201)
    _replayed(res, replayed)
    return res


@router.get("/studies/{study_id}", response_model=StudyDetail)
def get_study(study_id: RowId, staff: Reader, s: SessionDep) -> dict[str, Any]:
    st = _study(s, study_id)
    return {
        **study_summary(s, st),
        "protocol": st.protocol,
        "protocol_yaml": st.protocol_yaml,
        "seed": st.seed,
        "open_link": open_link(st),
    }


class StatusBody(BaseModel):
    status: str = Field(..., pattern="^(open|closed)$")
    reason: Clean = Field("", max_length=500)


@router.post("/studies/{study_id}/status", response_model=StudySummary)
def set_study_status(
    study_id: RowId, body: StatusBody, staff: Runner, s: SessionDep
) -> dict[str, Any]:
    """Open or close recruitment (a closed study's unused links stop working)."""
    st = _study(s, study_id)
    before = st.status
    st.status = body.status
    repo.log_event(
        s,
        staff.actor,
        f"study.{'opened' if body.status == 'open' else 'closed'}",
        study_id=st.id,
        payload={"from": before, "reason": body.reason.strip()},
    )
    return study_summary(s, st)


class LinksBody(BaseModel):
    n: int = Field(..., ge=1, le=MAX_LINKS)


@router.post("/studies/{study_id}/links", response_model=list[NewLink])
def create_links(
    study_id: RowId,
    body: LinksBody,
    staff: Runner,
    request: Request,
    response: Response,
    key: IdempotencyKey = None,
) -> list[dict[str, Any]]:
    """Generate `n` single-use participant links; conditions follow the permuted blocks. With
    an `Idempotency-Key`, a repeat creates nothing and answers the first batch."""

    def make() -> list[dict[str, Any]]:
        # its own session: the idempotency layer remembers the links only once committed
        with db.session_scope() as s:
            st = _study(s, study_id)
            if st.status != "open":
                raise HTTPException(409, "recruitment is closed: open the study first")
            parts = repo.create_participants(s, st, body.n, actor=staff.actor)
            return [
                {"id": p.id, "code": p.code, "condition": p.condition, "link": link(p.code)}
                for p in parts
            ]

    links, replayed = idempotency.store(request).run(
        staff.id, key, f"links:{study_id}:{body.n}", make
    )
    _replayed(response, replayed)
    return links


def file_answer(media_type: str, description: str, binary: bool = False) -> dict[int | str, Any]:
    """The OpenAPI `responses` of a route that answers a file (a string, not JSON)."""
    schema = {"type": "string", **({"format": "binary"} if binary else {})}
    return {200: {"content": {media_type: {"schema": schema}}, "description": description}}


@router.get(
    "/studies/{study_id}/links.csv",
    response_class=StreamingResponse,
    responses=file_answer("text/csv", "participant_id, code, condition, status, link"),
)
def links_csv(
    study_id: RowId,
    staff: Runner,
    s: SessionDep,
    unused: Annotated[bool, Query(description="only links not used yet")] = False,
) -> StreamingResponse:
    _study(s, study_id)
    rows = [
        (p.id, p.code, p.condition, p.status, link(p.code))
        for p in repo.study_participants(s, study_id, invited_only=unused)
    ]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(("participant_id", "code", "condition", "status", "link"))
    w.writerows(rows)
    return StreamingResponse(
        iter([buf.getvalue()]),
        media_type="text/csv",
        headers={
            "Content-Disposition": f'attachment; filename="study{study_id}_links.csv"',
            "Cache-Control": "no-store",
        },
    )


# -- participants ------------------------------------------------------------------------------


def _trial_summary(t: Trial) -> dict[str, Any]:
    m = t.metrics or {}
    return {
        "id": t.id,
        "seq": t.seq,
        "phase": t.phase,
        "phase_index": t.phase_index,
        "attempt": t.attempt,
        "assistance": t.assistance,
        "status": t.status,
        "end_reason": t.end_reason,
        "excluded": t.excluded,
        "exclusion_reason": t.exclusion_reason,
        "started_at": iso(t.started_at),
        "ended_at": iso(t.ended_at),
        "metrics": {k: m[k] for k in SUMMARY_METRICS if k in m},
        "client": t.client,
    }  # the page's client conditions (client_conditions.py)


def participant_rows(
    session: Any, live: Live, study_id: int, only: list[int] | None = None
) -> list[dict[str, Any]]:
    """The participant table's rows: one query for the participants, one for their trials."""
    st = _study(session, study_id)
    names = steps(repo.study_protocol(st))
    trials = repo.trials_by_participant(session, study_id, only=only)
    out = []
    for p in repo.study_participants(session, study_id, only=only):
        here = live.row_live(p.id)
        running = here.running
        # A trial running on another app host is known from the database only.
        elsewhere = (
            None
            if running
            else next(
                (
                    t
                    for t in reversed(trials.get(p.id, []))
                    if t.status == "running" and t.host not in (None, live.host_name)
                ),
                None,
            )
        )
        out.append(
            {
                "id": p.id,
                "code": p.code,
                "condition": p.condition,
                "status": p.status,
                "excluded": p.excluded,
                "exclusion_reason": p.exclusion_reason,
                "is_bot": p.is_bot,
                "step_index": p.current_step,
                "step": names[min(p.current_step, len(names) - 1)],
                "n_steps": len(names),
                "last_seen_at": iso(p.last_seen_at),
                "system_check": p.system_check,  # before consent: measurements and outcome
                "trials": [_trial_summary(t) for t in trials.get(p.id, [])],
                "host": p.host,
                "route": route_key(p.code),  # the app host that last served them
                "live": {
                    "running": running or elsewhere is not None,
                    "paused": here.paused,
                    "paused_by_experimenter": here.paused_by_experimenter,
                    "trial_id": here.trial_id if running else (elsewhere.id if elsewhere else None),
                    "host": live.host_name if running else (elsewhere.host if elsewhere else None),
                },
            }
        )
    return out


def for_role(row: dict[str, Any], staff: Staff) -> dict[str, Any]:
    """A participant row as `staff` may see it. Participant codes (bearer credentials: a code
    opens the participant's page and acts as them) go to the roles that hand out links and
    run sessions; an analyst gets `code: null`, and no panel identifiers (which open the
    participant's page through the study's open link). The participant id is the
    pseudonym everyone shares."""
    if staff.can_run:
        return row
    out = {**row, "code": None}
    if out.get("panel"):
        out["panel"] = {**out["panel"], "pid": None, "params": {}}
    return out


class RowLive(BaseModel):
    running: bool
    paused: bool
    paused_by_experimenter: bool
    trial_id: int | None
    host: str | None = Field(description="the app host running the trial")


class ParticipantRow(BaseModel):
    """A row of the dashboard's participant table (also streamed as `row` events)."""

    id: int
    code: str | None = Field(description="the link code; null for read-only roles")
    condition: str
    status: str
    excluded: bool
    exclusion_reason: str | None
    is_bot: bool
    step_index: int
    step: str
    n_steps: int
    last_seen_at: str | None
    system_check: dict[str, Any] | None = Field(description="measurements and outcome")
    trials: list[dict[str, Any]] = Field(description="id, seq, phase, status, metrics, ...")
    host: str | None = Field(description="the app host that last served them")
    route: str = Field(description="the proxy's key to the participant's host")
    live: RowLive


class ParticipantDetail(ParticipantRow):
    study: dict[str, Any] = Field(description="id, name, task, conditions")
    steps: list[str]
    view_url: str | None = Field(description="the participant's own 3D view, while it runs")
    can_change_condition: bool
    panel: dict[str, Any] | None = Field(description="name, pid, params, withdrawn_at")


class LiveAnswer(BaseModel):
    """The running trial's latest tick (fields of its status: tick, t, speed, pose, raw and
    applied control, alpha, phi_zpd, goal, watchdog, beam, view_url) and the live workers."""

    model_config = ConfigDict(extra="allow")

    running: bool
    workers: int = Field(description="live participant workers of this host")
    max_workers: int = Field(description="their bound (0: none)")


@router.get("/studies/{study_id}/participants", response_model=list[ParticipantRow])
def list_participants(
    study_id: RowId, request: Request, staff: Reader, s: SessionDep
) -> list[dict[str, Any]]:
    return [for_role(row, staff) for row in participant_rows(s, _live(request), study_id)]


@router.get("/participants/{pid}", response_model=ParticipantDetail)
def get_participant(pid: RowId, request: Request, staff: Reader, s: SessionDep) -> dict[str, Any]:
    live = _live(request)
    p = _participant(s, pid)
    row = participant_rows(s, live, p.study_id, only=[pid])[0]
    st = s.get_one(Study, p.study_id)
    row["study"] = {
        "id": st.id,
        "name": st.name,
        "task": st.task,
        "conditions": st.protocol.get("conditions", []),
    }
    row["steps"] = steps(repo.study_protocol(st))
    row["view_url"] = live.view_url(pid) if staff.role in LIVE_ROLES else None
    row["can_change_condition"] = not repo.started_practice(s, pid)
    # staff only (never in the participant table's rows, which stream to every dashboard)
    row["panel"] = (
        {
            "name": p.panel,
            "pid": p.panel_pid,
            "params": p.panel_params or {},
            "withdrawn_at": iso(p.withdrawn_at),
        }
        if p.panel or p.withdrawn_at
        else None
    )
    return for_role(row, staff)


@router.get("/participants/{pid}/live", response_model=LiveAnswer)
def live_status(pid: RowId, request: Request, staff: Reader) -> dict[str, Any]:
    """The running trial's latest tick (raw input, applied control, alpha, phi_zpd, pose) and
    its latest PSN decision (`beam`: tick, t, phi_mean, reward, j, chosen, alpha, goals);
    `workers` / `max_workers`: the study server's live participant workers and their bound."""
    live = _live(request)
    status = live.participant_status(pid)
    if status is None:
        return {"running": False, **live.worker_counts()}
    return {
        "running": True,
        **live.worker_counts(),
        **status,
        "view_url": live.view_url(pid) if staff.role in LIVE_ROLES else None,
    }


class Done(BaseModel):
    ok: bool


class TrialDone(Done):
    trial_id: int | None = Field(description="the running trial's id")


class AbortDone(BaseModel):
    aborted: bool = Field(description="this abort ended the trial (false: it had ended first)")
    trial_id: int | None = Field(description="None: nothing was running")
    outcome: str


class ConditionDone(Done):
    condition: str


class DeleteDone(Done):
    model_config = ConfigDict(extra="allow")  # whatever else the deletion counts

    trials: int = Field(description="trials deleted")
    samples: int = Field(description="samples deleted")


_REFUSED = {interventions.NotFound: 404, interventions.Conflict: 409, interventions.Invalid: 422}


@contextmanager
def _refusals() -> Iterator[None]:
    """An intervention's refusal as the HTTP error the dashboard shows (its message)."""
    try:
        yield
    except interventions.Refused as exc:
        raise HTTPException(_REFUSED[type(exc)], str(exc)) from exc


@router.post("/participants/{pid}/pause", response_model=TrialDone)
def pause(pid: RowId, body: Reason, request: Request, staff: Runner) -> dict[str, Any]:
    """Pause the participant's running trial (the participant sees why it stopped)."""
    with _refusals():
        tid = interventions.pause(_live(request), pid, staff.actor, _reason(body))
    return {"ok": True, "trial_id": tid}


@router.post("/participants/{pid}/resume", response_model=TrialDone)
def resume(pid: RowId, body: Reason, request: Request, staff: Runner) -> dict[str, Any]:
    with _refusals():
        tid = interventions.resume(_live(request), pid, staff.actor, _reason(body))
    return {"ok": True, "trial_id": tid}


@router.post("/participants/{pid}/abort", response_model=AbortDone)
def abort(pid: RowId, body: Reason, request: Request, staff: Runner) -> dict[str, Any]:
    """Abort the running trial: it is marked interrupted and the participant redoes it."""
    with _refusals():
        out = interventions.abort(_live(request), pid, staff.actor, _reason(body))
    return {"aborted": out.aborted, "trial_id": out.trial_id, "outcome": out.outcome}


@router.post("/participants/{pid}/exclude", response_model=Done)
def exclude_participant(
    pid: RowId, body: Reason, request: Request, staff: Runner
) -> dict[str, Any]:
    """Exclude a participant from the analysis; a running trial is stopped."""
    with _refusals():
        interventions.exclude_participant(_live(request), pid, staff.actor, _reason(body))
    return {"ok": True}


@router.post("/trials/{trial_id}/exclude", response_model=Done)
def exclude_trial(trial_id: RowId, body: Reason, request: Request, staff: Runner) -> dict[str, Any]:
    with _refusals():
        interventions.exclude_trial(_live(request), trial_id, staff.actor, _reason(body))
    return {"ok": True}


class ConditionBody(Reason):
    condition: Clean = Field(..., min_length=1, max_length=32)


@router.post("/participants/{pid}/condition", response_model=ConditionDone)
def change_condition(
    pid: RowId, body: ConditionBody, request: Request, staff: Runner
) -> dict[str, Any]:
    """Change the condition; refused once a practice (non-baseline) trial has started."""
    reason = _reason(body)
    with _refusals():
        condition = interventions.change_condition(
            _live(request), pid, body.condition, staff.actor, reason
        )
    return {"ok": True, "condition": condition}


class DeleteBody(Reason):
    confirm: Clean = Field(
        ..., max_length=100, description="the participant's code, typed to confirm"
    )


@router.post("/participants/{pid}/delete", response_model=DeleteDone)
def delete_participant(
    pid: RowId, body: DeleteBody, request: Request, staff: Runner
) -> dict[str, Any]:
    """Delete one participant and their data on request (trials, samples, answers, their own
    audit entries: server/study/scrub.py); the audit log keeps that it happened, by whom, why
    and in which arm, and the staff's entries about them without the link."""
    reason = _reason(body)
    with _refusals():
        counts = interventions.delete_participant(
            _live(request), pid, body.confirm, staff.actor, reason
        )
    replays = getattr(request.app.state, "replays", None)  # admin_live.Replays
    trial_ids = set(counts.pop("trial_ids", []))
    if replays is not None and trial_ids:  # no replay shows what is gone
        replays.stop_trials(trial_ids)
    return {"ok": True, **counts}


# -- audit log ---------------------------------------------------------------------------------


def query_events(
    session: Any,
    *,
    study_id: int | None = None,
    participant_id: int | None = None,
    trial_id: int | None = None,
    action: str | None = None,
    actor: str | None = None,
    before: int | None = None,
    limit: int = 200,
) -> list[dict[str, Any]]:
    rows = repo.events(
        session,
        study_id=study_id,
        participant_id=participant_id,
        trial_id=trial_id,
        action_prefix=clean_text(action or ""),
        actor_part=clean_text(actor or ""),
        before=before,
        limit=limit,
    )
    return [
        {
            "id": e.id,
            "at": iso(e.at),
            "actor": e.actor,
            "action": e.action,
            "study_id": e.study_id,
            "participant_id": e.participant_id,
            "trial_id": e.trial_id,
            "payload": e.payload,
        }
        for e in rows
    ]


class AuditEvent(BaseModel):
    id: int
    at: str | None
    actor: str
    action: str
    study_id: int | None
    participant_id: int | None
    trial_id: int | None
    payload: dict[str, Any] | None


@router.get("/events", response_model=list[AuditEvent])
def list_events(
    staff: Reader,
    s: SessionDep,
    study_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
    participant_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
    trial_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
    action: Annotated[str | None, Query(max_length=64)] = None,
    actor: Annotated[str | None, Query(max_length=120)] = None,
    before: Annotated[int | None, Query(ge=0, le=2**62)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[dict[str, Any]]:
    """The audit log, newest first; `action` is a prefix (e.g. `intervention.`), `actor` a
    substring; page with `before` = the last id seen."""
    return query_events(
        s,
        study_id=study_id,
        participant_id=participant_id,
        trial_id=trial_id,
        action=action,
        actor=actor,
        before=before,
        limit=limit,
    )


# -- export ------------------------------------------------------------------------------------

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # the zip's scratch files could not be written
DISK_FULL_RETRY_S = 60


def _log_export(staff: Staff, study_id: int, what: str) -> None:
    # committed at once, not SessionDep: no write transaction may stay open while the export
    # reads (SQLite: it would hold the write lock against the sample writer)
    with db.session_scope() as s:
        _study(s, study_id)
        repo.log_event(s, staff.actor, "study.exported", study_id=study_id, payload={"what": what})


@router.get(
    "/studies/{study_id}/export/{table}.csv",
    response_class=StreamingResponse,
    responses=file_answer("text/csv", "the table's CSV (header row first)"),
)
def export_table_csv(study_id: RowId, table: str, staff: Reader) -> StreamingResponse:
    """One table (participants, participants_wide, trials, samples, answers, events) as CSV,
    streamed chunk by chunk by the export writer (`server.storage.export.stream_csv`). An
    analyst's export is pseudonymous: participant ids, without link codes or panel ids."""
    from server.storage import export

    if table not in export.TABLES:
        raise HTTPException(404, f"unknown table {table!r}; known: {', '.join(export.TABLES)}")
    _log_export(staff, study_id, f"{table}.csv")
    return StreamingResponse(
        export.stream_csv(db.get_engine(), study_id, table, pseudonymous=not staff.can_run),
        media_type="text/csv",
        headers={
            "Content-Disposition": f'attachment; filename="study{study_id}_{table}.csv"',
            "Cache-Control": "no-store",
        },
    )


@router.get(
    "/studies/{study_id}/export.zip",
    response_class=StreamingResponse,
    responses=file_answer("application/zip", "manifest.json and every table", binary=True),
)
def export_zip(
    study_id: RowId,
    staff: Reader,
    format: Annotated[str, Query(pattern="^(csv|parquet)$")] = "parquet",
) -> FileResponse:
    """Every table of the study and manifest.json in one zip, written by
    `server.storage.export.export_study` (chunked: memory does not grow with the samples) to
    scratch files; when the disk is full, 503 with Retry-After, the scratch files removed."""
    from server.storage import export

    _log_export(staff, study_id, f"zip:{format}")
    tmp = Path(tempfile.mkdtemp(prefix="psnlab-export-"))
    try:
        summary = export.export_study(
            db.get_engine(),
            study_id,
            tmp / "study",
            formats=(format,),
            pseudonymous=not staff.can_run,  # an analyst's: no link codes, no panel ids
        )
        zpath = tmp / f"study{study_id}_{format}.zip"
        with zipfile.ZipFile(
            zpath, "w", zipfile.ZIP_DEFLATED if format == "csv" else zipfile.ZIP_STORED
        ) as z:
            for path in sorted(summary.out_dir.iterdir()):
                z.write(path, path.name)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno in DISK_FULL:
            raise HTTPException(
                503,
                "the server's disk is full: the export could not be written; nothing was "
                "changed. Try again once space is freed.",
                headers={"Retry-After": str(DISK_FULL_RETRY_S)},
            ) from None
        raise
    return FileResponse(
        zpath,
        media_type="application/zip",
        filename=zpath.name,
        background=BackgroundTask(shutil.rmtree, tmp, True),
    )


# -- accounts (admin only) ---------------------------------------------------------------------


class Account(BaseModel):
    id: int
    username: str
    role: str
    active: bool
    created_at: str | None


class NewAccount(BaseModel):
    id: int
    username: str
    role: str
    active: bool
    one_time_password: str = Field(description="shown once; its owner must change it")


class AccountActive(BaseModel):
    id: int
    active: bool


@router.get("/accounts", response_model=list[Account])
def list_accounts(staff: AdminOnly, s: SessionDep) -> list[dict[str, Any]]:
    return [
        {
            "id": e.id,
            "username": e.username,
            "role": e.role,
            "active": e.active,
            "created_at": iso(e.created_at),
        }
        for e in repo.experimenters(s)
    ]


class AccountBody(BaseModel):
    username: str = Field(..., min_length=2, max_length=80, pattern=r"^[A-Za-z0-9_.@-]+$")
    role: str = Field(..., pattern="^(" + "|".join(ROLES) + ")$")


@router.post("/accounts", status_code=201, response_model=NewAccount)
def create_account(
    body: AccountBody,
    staff: AdminOnly,
    request: Request,
    response: Response,
    key: IdempotencyKey = None,
) -> dict[str, Any]:
    """A new account with a one-time password (shown once to its creator; its owner must change
    it). With an `Idempotency-Key`, a repeat creates nothing and answers the first account (to
    the same admin only)."""

    def make() -> dict[str, Any]:
        pw = new_password()
        # its own session: the idempotency layer remembers the account only once committed
        with db.session_scope() as s:
            if repo.experimenter_exists(s, body.username):
                raise HTTPException(409, f"an account named {body.username!r} exists already")
            e = repo.create_experimenter(s, body.username, hash_password(pw), body.role)
            repo.log_event(
                s,
                staff.actor,
                "account.created",
                payload={"username": body.username, "role": body.role},
            )
            return {
                "id": e.id,
                "username": e.username,
                "role": e.role,
                "active": e.active,
                "one_time_password": pw,
            }

    account, replayed = idempotency.store(request).run(
        staff.id, key, f"account:{body.username}:{body.role}", make
    )
    _replayed(response, replayed)
    return account


class ActiveBody(BaseModel):
    active: bool


@router.post("/accounts/{account_id}/active", response_model=AccountActive)
def set_account_active(
    account_id: RowId, body: ActiveBody, staff: AdminOnly, s: SessionDep
) -> dict[str, Any]:
    e = s.get(Experimenter, account_id)
    if e is None:
        raise HTTPException(404, f"no account {account_id}")
    if e.id == staff.id and not body.active:
        raise HTTPException(409, "you cannot deactivate your own account")
    e.active = body.active
    if not body.active:  # its sessions end now (they must not come back on reactivation)
        end_sessions(s, e.id)
    repo.log_event(
        s,
        staff.actor,
        "account." + ("activated" if body.active else "deactivated"),
        payload={"username": e.username},
    )
    return {"id": e.id, "active": e.active}
