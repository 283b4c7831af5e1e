"""The repository layer: the one place that reads and writes rows for the study engine, the
admin API, the estimator training and the analysis. Functions take a Session and commit
nothing themselves (the caller's `session_scope` does)."""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Iterable, Mapping
from typing import Any, cast

import pandas as pd
from sqlalchemy import (
    CursorResult,
    Delete,
    Update,
    and_,
    exists,
    func,
    insert,
    select,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.storage import event_payloads
from server.storage.models import (
    SAMPLE_COLUMNS,
    Event,
    Experimenter,
    Participant,
    PsnDecision,
    Sample,
    Study,
    Trial,
    ZpdArtifact,
    utcnow,
)
from server.study.assignment import condition_for
from server.study.protocol import Protocol, protocol_hash


def new_code() -> str:
    """A participant link code: 192 bits from the OS's CSPRNG, URL-safe (32 characters)."""
    return secrets.token_urlsafe(24)


def log_event(
    session: Session,
    actor: str,
    action: str,
    *,
    study_id: int | None = None,
    participant_id: int | None = None,
    trial_id: int | None = None,
    payload: dict[str, Any] | None = None,
    at: dt.datetime | None = None,
) -> Event:
    ev = Event(
        actor=actor,
        action=action,
        study_id=study_id,
        participant_id=participant_id,
        trial_id=trial_id,
        payload=event_payloads.capped(payload),  # never above PSNLAB_EVENT_PAYLOAD_MAX
        at=at or utcnow(),
    )
    session.add(ev)
    return ev


def rows_matched(session: Session, stmt: Update | Delete) -> int:
    """Execute an UPDATE or DELETE; how many rows it matched. (Session.execute is typed as
    returning a Result; for these statements it is a CursorResult, which has the rowcount.)"""
    return cast("CursorResult[Any]", session.execute(stmt)).rowcount


def create_study(
    session: Session,
    protocol: Protocol,
    protocol_yaml: str,
    name: str | None = None,
    seed: int | None = None,
    actor: str = "system",
) -> Study:
    study = Study(
        name=name or protocol.name,
        task=protocol.task,
        protocol_yaml=protocol_yaml,
        protocol=protocol.model_dump(mode="json"),
        protocol_hash=protocol_hash(protocol_yaml),
        status="open",
        seed=secrets.randbits(31) if seed is None else seed,
        # the open link of a panel study (server/api/recruitment.py); 192 random bits
        link_token=new_code() if protocol.recruitment is not None else None,
    )
    session.add(study)
    session.flush()
    log_event(
        session,
        actor,
        "study.created",
        study_id=study.id,
        payload={"name": study.name, "protocol_hash": study.protocol_hash, "seed": study.seed},
    )
    return study


def study_protocol(study: Study) -> Protocol:
    return Protocol.model_validate(study.protocol)


ASSIGN_TRIES = 5  # concurrent creations of one study's participants (several app hosts)


def create_participants(
    session: Session, study: Study, n: int, *, is_bot: bool = False, actor: str = "system"
) -> list[Participant]:
    """Add n participants with fresh codes; conditions follow the study's permuted blocks.
    The next positions of the assignment are taken in a savepoint: when another app host took
    them first (the unique assignment_index), they are taken again after its."""
    protocol = study_protocol(study)
    for attempt in range(ASSIGN_TRIES):
        last = session.scalar(
            select(func.coalesce(func.max(Participant.assignment_index), -1)).where(
                Participant.study_id == study.id
            )
        )
        assert last is not None  # an aggregate has one row; coalesce makes it non-null
        start = last + 1
        out = []
        try:
            with session.begin_nested():
                for i in range(start, start + n):
                    cond = condition_for(
                        protocol.conditions, i, study.seed, protocol.assignment.blocks_of
                    )
                    p = Participant(
                        study_id=study.id,
                        code=new_code(),
                        condition=cond,
                        assignment_index=i,
                        is_bot=is_bot,
                        status="invited",
                        current_step=0,
                    )
                    session.add(p)
                    out.append(p)
            break
        except IntegrityError:
            if attempt == ASSIGN_TRIES - 1:
                raise
    for p in out:
        log_event(
            session,
            actor,
            "participant.created",
            study_id=study.id,
            participant_id=p.id,
            payload={
                "condition": p.condition,
                "assignment_index": p.assignment_index,
                "is_bot": is_bot,
            },
        )
    return out


def participant_by_code(session: Session, code: str) -> Participant | None:
    if not code or len(code) > 64:
        return None
    return session.scalar(select(Participant).where(Participant.code == code))


def create_experimenter(
    session: Session, username: str, password_hash: str, role: str
) -> Experimenter:
    e = Experimenter(username=username, password_hash=password_hash, role=role)
    session.add(e)
    session.flush()
    log_event(
        session, "system", "experimenter.created", payload={"username": username, "role": role}
    )
    return e


def calibration_trials(session: Session, study_id: int, task: str) -> list[Trial]:
    """Completed, non-excluded trials of a study for a task, with assistance mode and metrics."""
    return list(
        session.scalars(
            select(Trial)
            .join(Participant)
            .where(
                Trial.study_id == study_id,
                Trial.task == task,
                Trial.status == "completed",
                Trial.excluded.is_(False),
                Participant.excluded.is_(False),
            )
            .order_by(Trial.id)
        )
    )


def samples_frame(session: Session, trial_ids: list[int]) -> pd.DataFrame:
    """All samples of the given trials, ordered by trial and tick."""
    if not trial_ids:
        return pd.DataFrame(columns=list(SAMPLE_COLUMNS))
    frames = []
    conn = session.connection()
    for i in range(0, len(trial_ids), 500):
        stmt = (
            select(*Sample.__table__.columns)
            .where(Sample.trial_id.in_(trial_ids[i : i + 500]))
            .order_by(Sample.trial_id, Sample.tick)
        )
        frames.append(pd.read_sql(stmt, conn))
    return pd.concat(frames, ignore_index=True)


def sample_values(session: Session, trial_ids: list[int], column: str) -> list[float]:
    """One column of the given trials' samples (e.g. `alpha`), in trial and tick order."""
    if column not in SAMPLE_COLUMNS:
        raise ValueError(f"no samples column {column!r}")
    out: list[float] = []
    col = Sample.__table__.c[column]
    for i in range(0, len(trial_ids), 500):
        stmt = (
            select(col)
            .where(Sample.trial_id.in_(trial_ids[i : i + 500]))
            .order_by(Sample.trial_id, Sample.tick)
        )
        out += session.scalars(stmt)
    return out


DECISION_FIELDS = ("tick", "t", "chosen", "alpha", "phi_mean", "reward", "j", "goals", "ids")


def add_psn_decisions(
    session: Session, trial_id: int, decisions: Iterable[Mapping[str, Any]]
) -> int:
    """Store a trial's PSN decisions (dicts as the runner collects them: tick, t and
    BeamRecord.to_dict()); returns how many."""
    rows = [{"trial_id": trial_id, **{k: d.get(k) for k in DECISION_FIELDS}} for d in decisions]
    if rows:
        session.execute(insert(PsnDecision), rows)
    return len(rows)


def has_psn_decisions(session: Session, trial_id: int) -> bool:
    return (
        session.scalar(select(PsnDecision.tick).where(PsnDecision.trial_id == trial_id).limit(1))
        is not None
    )


def psn_decisions(session: Session, trial_id: int) -> list[dict[str, Any]]:
    """A trial's PSN decisions in tick order, as dicts of DECISION_FIELDS."""
    out = session.scalars(
        select(PsnDecision).where(PsnDecision.trial_id == trial_id).order_by(PsnDecision.tick)
    )
    return [{k: getattr(d, k) for k in DECISION_FIELDS} for d in out]


def save_zpd_artifact(
    session: Session,
    task: str,
    kind: str,
    params: dict[str, Any],
    provenance: dict[str, Any],
    *,
    sha256: str,
    features: str,
    report: dict[str, Any] | None = None,
    study_id: int | None = None,
    participant_id: int | None = None,
    version: int | None = None,
    actor: str = "system",
) -> ZpdArtifact:
    """Store an estimator as the next version for its task (or as `version`: 0 is the
    shipped one) and return its row. An estimator is its content: one already stored with the
    same hash is returned as it is."""
    same = session.scalar(select(ZpdArtifact).where(ZpdArtifact.sha256 == sha256))
    if same is not None:
        return same
    if version is None:
        newest = session.scalar(
            select(func.max(ZpdArtifact.version)).where(ZpdArtifact.task == task)
        )
        version = max(newest or 0, 0) + 1
    row = ZpdArtifact(
        task=task,
        kind=kind,
        version=version,
        sha256=sha256,
        features=features,
        params=params,
        provenance={**provenance, "saved_at": utcnow().isoformat()},
        report=report,
        study_id=study_id,
        participant_id=participant_id,
    )
    session.add(row)
    session.flush()
    log_event(
        session,
        actor,
        "zpd.saved",
        study_id=study_id,
        participant_id=participant_id,
        payload={"task": task, "kind": kind, "version": version, "sha256": sha256},
    )
    return row


def zpd_artifacts(session: Session, task: str | None = None) -> list[ZpdArtifact]:
    """Stored estimators, by task and version."""
    stmt = select(ZpdArtifact).order_by(ZpdArtifact.task, ZpdArtifact.version)
    if task is not None:
        stmt = stmt.where(ZpdArtifact.task == task)
    return list(session.scalars(stmt))


def zpd_artifact(session: Session, sha256: str) -> ZpdArtifact | None:
    return session.scalar(select(ZpdArtifact).where(ZpdArtifact.sha256 == sha256))


def load_zpd_artifact(
    session: Session, task: str, version: int | None = None
) -> ZpdArtifact | None:
    """A task's estimator by version (None: the newest)."""
    stmt = select(ZpdArtifact).where(ZpdArtifact.task == task)
    if version is not None:
        stmt = stmt.where(ZpdArtifact.version == version)
    return session.scalar(stmt.order_by(ZpdArtifact.version.desc()).limit(1))


def touch(participant: Participant, host: str | None = None) -> None:
    """The participant was seen now (by app host `host`, if named)."""
    participant.last_seen_at = dt.datetime.now(dt.UTC)
    if host is not None:
        participant.host = host


# -- the dashboard's listings ---------------------------------------------------------------


def studies(session: Session) -> list[Study]:
    """Every study, newest first."""
    return list(session.scalars(select(Study).order_by(Study.id.desc())))


def participant_counts(session: Session, study_id: int) -> dict[str, int]:
    """A study's participants by status."""
    return dict(
        session.execute(
            select(Participant.status, func.count())
            .where(Participant.study_id == study_id)
            .group_by(Participant.status)
        ).all()
    )


def study_participants(
    session: Session,
    study_id: int,
    *,
    only: Iterable[int] | None = None,
    invited_only: bool = False,
) -> list[Participant]:
    """A study's participants in id order; `only` these ids, `invited_only` links not used."""
    stmt = select(Participant).where(Participant.study_id == study_id)
    if only is not None:
        stmt = stmt.where(Participant.id.in_(list(only)))
    if invited_only:
        stmt = stmt.where(Participant.status == "invited")
    return list(session.scalars(stmt.order_by(Participant.id)))


def study_participant_ids(session: Session, study_id: int, among: Iterable[int]) -> list[int]:
    """Which of the ids `among` are participants of the study."""
    return list(
        session.scalars(
            select(Participant.id).where(
                Participant.id.in_(list(among)), Participant.study_id == study_id
            )
        )
    )


def trials_by_participant(
    session: Session, study_id: int, *, only: Iterable[int] | None = None
) -> dict[int, list[Trial]]:
    """A study's trials (of the participants `only`) grouped by participant, in id order: one
    query for a whole table."""
    stmt = select(Trial).where(Trial.study_id == study_id)
    if only is not None:
        stmt = stmt.where(Trial.participant_id.in_(list(only)))
    out: dict[int, list[Trial]] = {}
    for t in session.scalars(stmt.order_by(Trial.id)):
        out.setdefault(t.participant_id, []).append(t)
    return out


def events(
    session: Session,
    *,
    study_id: int | None = None,
    participant_id: int | None = None,
    trial_id: int | None = None,
    action_prefix: str = "",
    actor_part: str = "",
    before: int | None = None,
    limit: int = 200,
) -> list[Event]:
    """The audit log, newest first, filtered (`action_prefix`, `actor_part`: "" = any)."""
    stmt = select(Event)
    if study_id is not None:
        stmt = stmt.where(Event.study_id == study_id)
    if participant_id is not None:
        stmt = stmt.where(Event.participant_id == participant_id)
    if trial_id is not None:
        stmt = stmt.where(Event.trial_id == trial_id)
    if action_prefix:
        stmt = stmt.where(Event.action.startswith(action_prefix, autoescape=True))
    if actor_part:
        stmt = stmt.where(Event.actor.contains(actor_part, autoescape=True))
    if before is not None:
        stmt = stmt.where(Event.id < before)
    return list(session.scalars(stmt.order_by(Event.id.desc()).limit(limit)))


def experimenters(session: Session) -> list[Experimenter]:
    return list(session.scalars(select(Experimenter).order_by(Experimenter.id)))


def experimenter_exists(session: Session, username: str) -> bool:
    return (
        session.scalar(select(Experimenter.id).where(Experimenter.username == username)) is not None
    )


# -- the experimenter's interventions (server/study/interventions.py) -----------------------
# Each change is one conditional statement, so that of two experimenters (or an experimenter
# and the participant) acting at once exactly one changes the row; `False` = the other did.


def running_trial_id(session: Session, participant_id: int) -> int | None:
    """The participant's running trial (the latest, should a crash have left two)."""
    return session.scalar(
        select(Trial.id)
        .where(Trial.participant_id == participant_id, Trial.status == "running")
        .order_by(Trial.id.desc())
        .limit(1)
    )


def trial_status(session: Session, trial_id: int) -> str | None:
    return session.scalar(select(Trial.status).where(Trial.id == trial_id))


def exclude_participant(session: Session, participant_id: int, reason: str) -> bool:
    """Mark them excluded; False when they were already."""
    matched = rows_matched(
        session,
        update(Participant)
        .where(Participant.id == participant_id, Participant.excluded.is_(False))
        .values(excluded=True, exclusion_reason=reason, status="excluded"),
    )
    return matched == 1


def exclude_trial(session: Session, trial_id: int, reason: str) -> bool:
    """Mark the trial excluded; False when it was already."""
    matched = rows_matched(
        session,
        update(Trial)
        .where(Trial.id == trial_id, Trial.excluded.is_(False))
        .values(excluded=True, exclusion_reason=reason),
    )
    return matched == 1


def started_practice(session: Session, participant_id: int) -> bool:
    """Whether a trial other than a baseline one has started (the condition is then fixed)."""
    return (
        session.scalar(
            select(
                exists().where(Trial.participant_id == participant_id, Trial.phase != "baseline")
            )
        )
        or False
    )


def set_condition_before_practice(session: Session, participant_id: int, condition: str) -> bool:
    """Change the condition unless practice has started; one statement, so that a practice
    trial starting at the same moment makes it refuse (False)."""
    matched = rows_matched(
        session,
        update(Participant)
        .where(
            Participant.id == participant_id,
            ~exists().where(
                and_(Trial.participant_id == participant_id, Trial.phase != "baseline")
            ),
        )
        .values(condition=condition),
    )
    return matched == 1
