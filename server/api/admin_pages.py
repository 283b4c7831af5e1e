"""The dashboard's pages at /admin: server-rendered (Jinja2) with a light touch of JavaScript
(web/static/js/admin*.js) for the live table, the live monitor and the replay controls.

Why server-rendered: every page works from one request with no build step, is fast on a slow
lab PC, and keeps forms, labels and landmarks plain HTML for keyboards and screen readers; only
what must change without a reload (live status, traces, replay) is scripted."""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, File, Form, Request, UploadFile
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from server.api import admin as api
from server.api import admin_estimators, idempotency
from server.api.admin import RowId
from server.api.auth import ADMIN_ROLES, READ_ROLES, RUN_ROLES, Staff, _check_csrf, optional_staff
from server.api.deps import SessionDep
from server.api.templates import templates
from server.storage import db, repo
from server.storage.models import Participant, Study, Trial
from server.study.hosts import route_key
from server.study.plan import steps
from server.study.protocol import ProtocolError

router = APIRouter(include_in_schema=False)


class _Redirect(Exception):
    def __init__(self, response: Response) -> None:
        self.response = response


def _staff(request: Request, roles: frozenset[str] = READ_ROLES) -> Staff:
    staff = optional_staff(request)
    if staff is None:
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise _Redirect(RedirectResponse("/admin/login?next=" + quote(target), status_code=303))
    if staff.must_change_password:
        raise _Redirect(RedirectResponse("/admin/password", status_code=303))
    if staff.role not in roles:
        raise _Redirect(
            _render(
                request,
                "error.html",
                staff,
                status=403,
                message=f"Your role ({staff.role}) may not open this page.",
            )
        )
    return staff


def _render(
    request: Request, template: str, staff: Staff | None, status: int = 200, **context: Any
) -> HTMLResponse:
    return templates.TemplateResponse(
        request,
        template,
        {"staff": staff, **context},
        status_code=status,
        headers={"Cache-Control": "no-store"},
    )


def _not_found(request: Request, staff: Staff | None, what: str) -> HTMLResponse:
    """The dashboard's 404 page for a row that does not exist ("study 7")."""
    return _render(request, "error.html", staff, status=404, message=f"There is no {what}.")


def page(fn):
    import functools
    import inspect

    if inspect.iscoroutinefunction(fn):

        @functools.wraps(fn)
        async def wrapper(*a: Any, **kw: Any) -> Response:
            try:
                return await fn(*a, **kw)
            except _Redirect as r:
                return r.response

        return wrapper

    @functools.wraps(fn)
    def sync_wrapper(*a: Any, **kw: Any) -> Response:
        try:
            return fn(*a, **kw)
        except _Redirect as r:
            return r.response

    return sync_wrapper


@router.get("/admin", response_class=HTMLResponse)
@page
def studies_page(request: Request, s: SessionDep) -> Response:
    staff = _staff(request)
    studies = [api.study_summary(s, st) for st in repo.studies(s)]
    return _render(
        request,
        "studies.html",
        staff,
        studies=studies,
        errors=None,
        idempotency_key=idempotency.new_key(),
        estimator_options=admin_estimators.options(s),
    )


@router.post("/admin/studies", response_class=HTMLResponse)
@page
async def create_study_form(
    request: Request,
    protocol: Annotated[UploadFile, File()],
    name: Annotated[str, Form(max_length=200)] = "",
    estimator: Annotated[str, Form(max_length=80)] = "",
    idempotency_key: Annotated[str | None, Form(pattern=idempotency.KEY_PATTERN)] = None,
) -> Response:
    """The form's key (one per rendering of the page) makes a double submit one study."""
    staff = _staff(request, RUN_ROLES)
    await _check_csrf(request, staff)
    data = await protocol.read(api.MAX_PROTOCOL_BYTES + 1)
    filename = protocol.filename or "protocol.yaml"
    try:
        sid, _ = await run_in_threadpool(
            idempotency.store(request).run,
            staff.id,
            idempotency_key,
            api.upload_fingerprint(filename, data, name, estimator),
            lambda: api.create_study_from_upload(staff, filename, data, name, estimator),
        )
    except ProtocolError as exc:
        with db.session_scope() as s:  # only on this path: the upload itself has its own
            studies = [api.study_summary(s, st) for st in repo.studies(s)]
            options = admin_estimators.options(s)
        return _render(
            request,
            "studies.html",
            staff,
            status=422,
            studies=studies,
            errors=str(exc).splitlines(),
            filename=protocol.filename,
            name=name,
            idempotency_key=idempotency.new_key(),
            estimator_options=options,
            estimator=estimator,
        )
    return RedirectResponse(f"/admin/studies/{sid}", status_code=303)


@router.get("/admin/studies/{study_id}", response_class=HTMLResponse)
@page
def study_page(study_id: RowId, request: Request, s: SessionDep) -> Response:
    staff = _staff(request)
    st = s.get(Study, study_id)
    if st is None:
        return _not_found(request, staff, f"study {study_id}")
    study = {
        **api.study_summary(s, st),
        "protocol_yaml": st.protocol_yaml,
        "seed": st.seed,
        "steps": steps(repo.study_protocol(st)),
        "open_link": api.open_link(st),
        "zpd": admin_estimators.study_view(st),
        "n_sessions": repo.study_protocol(st).n_sessions(),  # >1: the day's sessions panel
    }
    from server.storage.export import TABLES

    return _render(request, "study.html", staff, study=study, tables=TABLES)


@router.get("/admin/participants/{pid}", response_class=HTMLResponse)
@page
def participant_page(pid: RowId, request: Request, s: SessionDep) -> Response:
    staff = _staff(request)
    p = s.get(Participant, pid)
    if p is None:
        return _not_found(request, staff, f"participant {pid}")
    st = s.get_one(Study, p.study_id)
    info = {
        "id": p.id,
        "code": p.code if staff.can_run else None,  # codes to the roles that run sessions
        "study_id": st.id,
        "study_name": st.name,
        "task": st.task,
        "conditions": st.protocol.get("conditions", []),
        "route": route_key(p.code),
    }  # the proxy's key to the participant's host
    return _render(request, "participant.html", staff, p=info)


@router.get("/admin/trials/{trial_id}/replay", response_class=HTMLResponse)
@page
def replay_page(trial_id: RowId, request: Request, s: SessionDep) -> Response:
    staff = _staff(request)
    t = s.get(Trial, trial_id)
    if t is None:
        return _not_found(request, staff, f"trial {trial_id}")
    p = s.get_one(Participant, t.participant_id)
    info = {
        "id": t.id,
        "seq": t.seq,
        "attempt": t.attempt,
        "phase": t.phase,
        "status": t.status,
        "assistance": t.assistance,
        "participant_id": p.id,
        "code": p.code if staff.can_run else None,
        "study_id": t.study_id,
        "route": route_key(p.code),
        "estimator": admin_estimators.trial_estimator(s, t),
    }
    return _render(request, "replay.html", staff, trial=info)


@router.get("/admin/estimators", response_class=HTMLResponse)
@page
def estimators_page(request: Request, s: SessionDep, task: str = "") -> Response:
    """Every stored phi_zpd estimator with its quality report and heatmap."""
    staff = _staff(request)
    task = task if task in admin_estimators.TASKS else ""
    arts = admin_estimators.listing(s, task or None)
    return _render(request, "estimators.html", staff, estimators=arts, task=task)


@router.get("/admin/audit", response_class=HTMLResponse)
@page
def audit_page(
    request: Request,
    s: SessionDep,
    study_id: str = "",
    participant_id: str = "",
    trial_id: str = "",
    action: str = "",
    actor: str = "",
    before: str = "",
) -> Response:
    staff = _staff(request)

    def num(v: str) -> int | None:
        v = v.strip()
        return int(v) if v.isdigit() and len(v) <= 9 else None  # ids are 32-bit

    filters = {
        "study_id": study_id,
        "participant_id": participant_id,
        "trial_id": trial_id,
        "action": action[:64],
        "actor": actor[:120],
    }
    events = api.query_events(
        s,
        study_id=num(study_id),
        participant_id=num(participant_id),
        trial_id=num(trial_id),
        action=action[:64] or None,
        actor=actor[:120] or None,
        before=num(before),
        limit=200,
    )
    older = None
    if len(events) == 200:
        q = "&".join(f"{k}={quote(str(v))}" for k, v in filters.items() if v)
        older = f"/admin/audit?{q}&before={events[-1]['id']}"
    return _render(request, "audit.html", staff, events=events, filters=filters, older=older)


@router.get("/admin/accounts", response_class=HTMLResponse)
@page
def accounts_page(request: Request, s: SessionDep) -> Response:
    staff = _staff(request, ADMIN_ROLES)
    accounts = [
        {"id": e.id, "username": e.username, "role": e.role, "active": e.active}
        for e in repo.experimenters(s)
    ]
    return _render(request, "accounts.html", staff, accounts=accounts)
