"""The dashboard's phi_zpd estimators (server/study/estimators.py): the stored artifacts with
their quality report and heatmap, training one from a study's calibration trials, the study's
frozen estimators and its participants' refits, and what went wrong with them at run time.

Routes under /api/admin (OpenAPI tag `admin`):
- `GET /estimators[?task=]` (any staff role): every artifact as `estimators.describe` shows it;
  the shipped defaults are imported first (as a study's creation would), so a fresh database
  lists them too.
- `GET /estimators/{sha256}/heatmap.png` (any staff role): `assist.plot.plot_zpd` of the
  artifact, rendered in a thread (matplotlib, one at a time) and kept in memory by hash (an
  artifact is its content: the picture never changes).
- `POST /studies/{id}/estimators` `{task, include_psn}` (experimenter, admin; CSRF; an
  `Idempotency-Key` like the other creating actions): trains on the study's completed trials
  and stores the next version -> 201 with the artifact; 422 `{detail}` when the trials cannot
  fit it (`train.TooLittleData`: nothing is stored).
- `GET /studies/{id}/estimators` (any staff role): the study's frozen estimators, those trained
  from it, its participants' refitted ones and the latest refits, failed refits and failed
  trial starts from the audit log (`zpd.refitted`, `zpd.refit_failed`, `trial.start_failed`).
  The study page reads it again whenever its event stream brings a change of one of the
  study's participants: the live layer's `zpd_refit`, `zpd_refit_failed` and
  `trial_start_failed` broadcasts each make one, and the audit log, which every host shares,
  says what happened (also after a reload, and on another host)."""

from __future__ import annotations

import re
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi import Path as FastPath
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.api import errors, idempotency
from server.api.admin import RowId, file_answer, iso
from server.api.auth import Reader, Runner
from server.api.deps import SessionDep
from server.api.idempotency import IdempotencyKey
from server.storage import db, repo
from server.storage.models import Participant, Study, Trial, ZpdArtifact
from server.study import estimators

router = APIRouter(
    prefix="/api/admin", tags=["admin"], responses=errors(400, 401, 403, 404, 409, 422)
)

TASKS = ("racing", "parking")
TASK_PATTERN = "^(racing|parking)$"
SHA_PATTERN = "^[0-9a-f]{64}$"
NOTICE_ACTIONS = {
    "zpd.refitted": "zpd_refit",
    "zpd.refit_failed": "zpd_refit_failed",
    "trial.start_failed": "trial_start_failed",
}  # audit-log action -> the live layer's message type
NOTICES = 20


# -- shapes -------------------------------------------------------------------------------------


class EstimatorInfo(BaseModel):
    """A stored phi_zpd estimator (its content left out)."""

    task: str
    version: int
    sha256: str
    kind: str
    features: str = Field(description="the feature set it was fitted on, e.g. linear:psn_park")
    source: str = Field(description="shipped | trained | refit")
    study_id: int | None = Field(description="the study it was trained from")
    participant_id: int | None = Field(description="a refit's participant")
    created_at: str | None
    provenance: dict[str, Any] = Field(description="training study, trials, counts, code, options")
    report: dict[str, Any] | None = Field(
        description="quality: rho_sa / rho_ua held-out rmse, r2, states, participants; folds; "
        "phi_positive_share, phi_quantiles, scale"
    )


class FrozenEstimator(BaseModel):
    sha256: str
    version: int


class ParticipantEstimator(BaseModel):
    participant_id: int
    sha256: str
    version: int | None = Field(description="None: the artifact is no longer stored")


class Notice(BaseModel):
    """A refit, a failed refit or a failed trial start, from the audit log."""

    id: int = Field(description="the audit event's id")
    at: str | None
    type: str = Field(description="zpd_refit | zpd_refit_failed | trial_start_failed")
    participant_id: int | None
    reason: str | None = Field(description="why it failed")
    sha256: str | None = Field(description="a refit's new estimator")
    version: int | None
    trials: int | None = Field(description="the trials a refit rests on")


class StudyEstimators(BaseModel):
    study_id: int
    task: str
    frozen: dict[str, FrozenEstimator] = Field(
        description="{mode: estimator} frozen at creation (empty: frozen at the first trial)"
    )
    trained: list[EstimatorInfo] = Field(description="estimators trained from this study")
    refits: list[ParticipantEstimator] = Field(description="participants' refitted estimators")
    notices: list[Notice] = Field(description="the latest, newest first")


class TrainBody(BaseModel):
    task: str = Field(..., pattern=TASK_PATTERN)
    include_psn: bool = Field(False, description="PSN trials feed rho_sa too (the paper: never)")


# -- queries ------------------------------------------------------------------------------------


def info(art: ZpdArtifact) -> dict[str, Any]:
    return {**estimators.describe(art), "created_at": iso(art.created_at)}


def listing(session: Session, task: str | None = None) -> list[dict[str, Any]]:
    """Every stored estimator (of `task`), the shipped ones imported first."""
    estimators.ensure_shipped(session)
    return [info(a) for a in repo.zpd_artifacts(session, task)]


def short(sha256: str) -> str:
    return sha256[:12]


def options(session: Session) -> dict[str, list[dict[str, str]]]:
    """The study form's estimator choices by task: value (the full hash) and label."""
    out: dict[str, list[dict[str, str]]] = {t: [] for t in TASKS}
    for d in listing(session):
        src = d["source"]
        if d["participant_id"]:
            src = f"refit of participant {d['participant_id']}"
        elif d["study_id"]:
            src = f"trained from study {d['study_id']}"
        out.setdefault(d["task"], []).append(
            {
                "value": d["sha256"],
                "label": f"version {d['version']} · {short(d['sha256'])} · {d['features']} · {src}",
            }
        )
    return {t: v for t, v in out.items() if v}


def frozen(study: Study) -> dict[str, dict[str, Any]]:
    """The study's frozen estimators as stored ({} before they are frozen)."""
    return {
        m: {"sha256": v["sha256"], "version": v["version"]}
        for m, v in (study.estimators or {}).items()
        if isinstance(v, dict) and "sha256" in v
    }


def study_view(study: Study) -> dict[str, Any]:
    """What the study page shows of its estimators: the frozen ones by mode, what the protocol
    (or the dashboard's choice) named, and the refit rule."""
    protocol = repo.study_protocol(study)
    rule = protocol.zpd_refit
    return {
        "frozen": frozen(study),
        "refs": {
            m: str(getattr(protocol.assist, m).estimator) for m in estimators.frozen_modes(protocol)
        },
        "refit_every": rule.every_trials if rule else None,
    }


def trial_estimator(session: Session, trial: Trial) -> dict[str, Any] | None:
    """The estimator a trial recorded (None: none recorded, e.g. a trial of before)."""
    if not trial.estimator_sha256:
        return None
    art = repo.zpd_artifact(session, trial.estimator_sha256)
    return {
        "sha256": trial.estimator_sha256,
        "version": trial.estimator_version,
        "refit_of": art.participant_id if art is not None else None,
        "stored": art is not None,
    }


def _refits(session: Session, study_id: int) -> list[dict[str, Any]]:
    rows = session.execute(
        select(Participant.id, Participant.estimator_sha256, ZpdArtifact.version)
        .outerjoin(ZpdArtifact, ZpdArtifact.sha256 == Participant.estimator_sha256)
        .where(Participant.study_id == study_id, Participant.estimator_sha256.is_not(None))
        .order_by(Participant.id)
    )
    return [{"participant_id": p, "sha256": sha, "version": v} for p, sha, v in rows]


def _trained(session: Session, study_id: int) -> list[dict[str, Any]]:
    rows = session.scalars(
        select(ZpdArtifact)
        .where(ZpdArtifact.study_id == study_id, ZpdArtifact.participant_id.is_(None))
        .order_by(ZpdArtifact.task, ZpdArtifact.version)
    )
    return [info(a) for a in rows]


def notices(
    session: Session, study_id: int, participant_id: int | None = None, limit: int = NOTICES
) -> list[dict[str, Any]]:
    found = [
        e
        for prefix in ("zpd.refit", "trial.start_failed")
        for e in repo.events(
            session,
            study_id=study_id,
            participant_id=participant_id,
            action_prefix=prefix,
            limit=limit,
        )
        if e.action in NOTICE_ACTIONS
    ]
    out = []
    for e in sorted(found, key=lambda e: e.id, reverse=True)[:limit]:
        p = e.payload or {}
        out.append(
            {
                "id": e.id,
                "at": iso(e.at),
                "type": NOTICE_ACTIONS[e.action],
                "participant_id": e.participant_id,
                "reason": p.get("reason"),
                "sha256": p.get("sha256"),
                "version": p.get("version"),
                "trials": p.get("trials"),
            }
        )
    return out


def _study(session: Session, study_id: int) -> Study:
    st = session.get(Study, study_id)
    if st is None:
        raise HTTPException(404, f"no study {study_id}")
    return st


# -- heatmaps -----------------------------------------------------------------------------------


class Heatmaps:
    """PNGs of phi_zpd by artifact hash, a few kept (LRU); one rendering at a time (matplotlib's
    pyplot is not thread-safe)."""

    def __init__(self, size: int = 32) -> None:
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()
        self._render = threading.Lock()

    def cached(self, sha256: str) -> bytes | None:
        with self._lock:
            png = self._items.get(sha256)
            if png is not None:
                self._items.move_to_end(sha256)
            return png

    def render(self, sha256: str, task: str, params: dict[str, Any]) -> bytes:
        from server.assist import zpd
        from server.assist.plot import plot_zpd

        with self._render:
            png = self.cached(sha256)  # another request may have drawn it meanwhile
            if png is not None:
                return png
            with tempfile.TemporaryDirectory(prefix="psnlab-zpd-") as tmp:
                path = plot_zpd(task, Path(tmp) / "zpd.png", zpd.from_dict(params))
                png = path.read_bytes()
        with self._lock:
            self._items[sha256] = png
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return png


HEATMAPS = Heatmaps()


# -- routes -------------------------------------------------------------------------------------


@router.get("/estimators", response_model=list[EstimatorInfo])
def list_estimators(
    staff: Reader,
    s: SessionDep,
    task: Annotated[str | None, Query(pattern=TASK_PATTERN)] = None,
) -> list[dict[str, Any]]:
    """Every stored phi_zpd estimator (of `task`) by task and version, with its provenance and
    quality report."""
    return listing(s, task)


@router.get(
    "/estimators/{sha256}/heatmap.png",
    response_class=Response,
    responses=file_answer("image/png", "phi_zpd over the task's states", binary=True),
)
async def heatmap(sha256: Annotated[str, FastPath(pattern=SHA_PATTERN)], staff: Reader) -> Response:
    """The estimator's phi_zpd heatmap (`psnlab plot zpd`): over the track at three speeds
    (racing), over the approach grid (parking)."""
    png = HEATMAPS.cached(sha256)
    if png is None:

        def load() -> tuple[str, dict[str, Any]] | None:
            # its own short session: the drawing that follows may take a second
            with db.session_scope() as s:
                art = repo.zpd_artifact(s, sha256)
                if art is None:
                    return None
                try:  # its content, checked against its hash
                    return art.task, estimators.CACHE.get(s, sha256).params
                except estimators.EstimatorUnavailable as exc:
                    raise HTTPException(409, str(exc)) from None

        found = await run_in_threadpool(load)
        if found is None:
            raise HTTPException(404, f"no estimator {sha256[:12]}")
        task, params = found
        png = await run_in_threadpool(HEATMAPS.render, sha256, task, params)
    return Response(
        png, media_type="image/png", headers={"Cache-Control": "private, max-age=86400"}
    )


@router.get("/studies/{study_id}/estimators", response_model=StudyEstimators)
def study_estimators(
    study_id: RowId,
    staff: Reader,
    s: SessionDep,
    participant_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
) -> dict[str, Any]:
    """The study's frozen estimators, those trained from it, its participants' refits and the
    latest refits and failures (`participant_id`: that participant's only)."""
    st = _study(s, study_id)
    return {
        "study_id": st.id,
        "task": st.task,
        "frozen": frozen(st),
        "trained": _trained(s, st.id),
        "refits": [
            r
            for r in _refits(s, st.id)
            if participant_id is None or r["participant_id"] == participant_id
        ],
        "notices": notices(s, st.id, participant_id),
    }


_SPACE = re.compile(r"\s+")


@router.post("/studies/{study_id}/estimators", status_code=201, response_model=EstimatorInfo)
async def train_estimator(
    study_id: RowId,
    body: TrainBody,
    staff: Runner,
    request: Request,
    key: IdempotencyKey = None,
) -> JSONResponse:
    """Train phi_zpd from the study's completed calibration trials (rho_sa from fixed-alpha
    `blended` trials, and PSN's only with `include_psn`; rho_ua from unassisted ones) and store
    it as the task's next version with its quality report. 422 with the reason, and nothing
    stored, when a model has too little data. The same data train the same content: the
    artifact already stored is answered."""
    from server.assist.train import TooLittleData

    def make() -> dict[str, Any]:
        # its own session: the idempotency layer remembers the artifact once it is committed
        with db.session_scope() as s:
            _study(s, study_id)
            art = estimators.train_from_study(
                s, study_id, body.task, include_psn=body.include_psn, actor=staff.actor
            )
            return info(art)

    try:
        out, replayed = await run_in_threadpool(
            idempotency.store(request).run,
            staff.id,
            key,
            f"zpd:{study_id}:{body.task}:{body.include_psn}",
            make,
        )
    except TooLittleData as exc:
        return JSONResponse({"detail": f"not trained, nothing stored: {exc}"}, status_code=422)
    except ValueError as exc:
        return JSONResponse({"detail": _SPACE.sub(" ", str(exc))}, status_code=422)
    res = JSONResponse(out, status_code=201)
    if replayed:
        res.headers[idempotency.REPLAYED_HEADER] = "true"
    return res
