"""The data model (SQLAlchemy 2.0 typed ORM). The schema is created only by the Alembic
migrations in `migrations/`; a test fails when the two drift apart."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    SmallInteger,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from server.storage.sample_row import PG_COPY_TYPES, SAMPLE_COLUMNS

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

ROLES = ("admin", "experimenter", "analyst")
PHASES = ("baseline", "practice", "evaluation", "evaluation_ood")
ASSISTANCE = ("none", "blended", "blended_matched", "psn")
TRIAL_STATUSES = ("pending", "running", "completed", "interrupted", "excluded")
PARTICIPANT_STATUSES = ("invited", "active", "completed", "withdrawn", "excluded")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dict[str, Any]: JSON, dt.datetime: DateTime(timezone=True)}


class Study(Base):
    __tablename__ = "studies"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    task: Mapped[str] = mapped_column(String(32))
    protocol_yaml: Mapped[str] = mapped_column(Text, doc="The protocol file as given, frozen.")
    protocol: Mapped[dict[str, Any]] = mapped_column(doc="The validated protocol, frozen.")
    protocol_hash: Mapped[str] = mapped_column(String(64), doc="sha256 of protocol_yaml.")
    status: Mapped[str] = mapped_column(String(16), default="open")  # open | closed
    seed: Mapped[int] = mapped_column(BigInteger, doc="Seed of the condition assignment.")
    link_token: Mapped[str | None] = mapped_column(
        String(64), unique=True, doc="The open link /s/{token} (a protocol with recruitment)."
    )
    estimators: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, doc="The phi_zpd artifact of each assisted mode, frozen: {mode: {sha256, version}}."
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    participants: Mapped[list[Participant]] = relationship(back_populates="study")


class Experimenter(Base):
    __tablename__ = "experimenters"
    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(80), unique=True)
    password_hash: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(16))  # admin | experimenter | analyst
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AdminSession(Base):
    """A logged-in experimenter's session; the cookie holds the token, the row its hash."""

    __tablename__ = "admin_sessions"
    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    csrf_token: Mapped[str] = mapped_column(String(64))
    experimenter_id: Mapped[int] = mapped_column(ForeignKey("experimenters.id", ondelete="CASCADE"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column()
    experimenter: Mapped[Experimenter] = relationship()


class Participant(Base):
    __tablename__ = "participants"
    # one place per panel participant in a study (server/study/recruitment.py); NULLs repeat.
    # One participant per position of the assignment: hosts creating at once cannot share one.
    __table_args__ = (
        UniqueConstraint("study_id", "panel_pid"),
        UniqueConstraint("assignment_index", "study_id"),
    )
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    code: Mapped[str] = mapped_column(String(64), unique=True, doc="Pseudonymous link code.")
    condition: Mapped[str] = mapped_column(String(32))
    assignment_index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="invited")
    consent_at: Mapped[dt.datetime | None] = mapped_column()
    current_step: Mapped[int] = mapped_column(Integer, default=0)
    excluded: Mapped[bool] = mapped_column(Boolean, default=False)
    exclusion_reason: Mapped[str | None] = mapped_column(Text)
    is_bot: Mapped[bool] = mapped_column(Boolean, default=False)
    completion_code: Mapped[str | None] = mapped_column(String(32))
    last_seen_at: Mapped[dt.datetime | None] = mapped_column()
    host: Mapped[str | None] = mapped_column(
        String(128), doc="The app host that last served them (PSNLAB_HOST_NAME)."
    )
    system_check: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, doc="The page's system check before consent (server/study/client_conditions.py)."
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column()
    panel: Mapped[str | None] = mapped_column(String(16), doc="Recruitment panel, if any.")
    panel_pid: Mapped[str | None] = mapped_column(
        String(128), doc="The panel's participant identifier (e.g. PROLIFIC_PID)."
    )
    panel_params: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, doc="The panel link's kept query parameters, by name."
    )
    withdrawn_at: Mapped[dt.datetime | None] = mapped_column()
    estimator_sha256: Mapped[str | None] = mapped_column(
        String(64), doc="Their phi_zpd refitted during the study (NULL: the study's frozen one)."
    )
    clock_offset_s: Mapped[float] = mapped_column(
        Float,
        default=0.0,
        server_default="0",
        doc="A bot's own clock ahead of the study clock, s (server/study/clock.py); 0 for people.",
    )
    study: Mapped[Study] = relationship(back_populates="participants")
    trials: Mapped[list[Trial]] = relationship(back_populates="participant", order_by="Trial.id")


class Trial(Base):
    __tablename__ = "trials"
    __table_args__ = (Index("ix_trials_participant_seq", "participant_id", "seq"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    task: Mapped[str] = mapped_column(String(32))
    phase: Mapped[str] = mapped_column(String(20))
    phase_index: Mapped[int] = mapped_column(Integer, doc="k of the phase's trials, from 0.")
    seq: Mapped[int] = mapped_column(Integer, doc="Position in the protocol's trial list.")
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    assistance: Mapped[str] = mapped_column(String(16))
    start_variant: Mapped[str | None] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    started_at: Mapped[dt.datetime | None] = mapped_column()
    ended_at: Mapped[dt.datetime | None] = mapped_column()
    excluded: Mapped[bool] = mapped_column(Boolean, default=False)
    exclusion_reason: Mapped[str | None] = mapped_column(Text)
    end_reason: Mapped[str | None] = mapped_column(String(64))
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    host: Mapped[str | None] = mapped_column(
        String(128), index=True, doc="The app host that ran it (PSNLAB_HOST_NAME)."
    )
    client: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, doc="Client conditions the page measured (server/study/client_conditions.py)."
    )
    estimator_sha256: Mapped[str | None] = mapped_column(
        String(64), doc="The phi_zpd artifact the trial ran with (zpd_artifacts.sha256)."
    )
    estimator_version: Mapped[int | None] = mapped_column(Integer)
    session: Mapped[int | None] = mapped_column(
        SmallInteger, doc="The protocol session (from 1) the trial belongs to."
    )
    participant: Mapped[Participant] = relationship(back_populates="trials")


class Sample(Base):
    """One simulation tick. The volume of the database: written in batches (SampleWriter).

    On PostgreSQL the foreign key to trials is enforced per statement by triggers, not per row
    (migration 0002: the per-row check halved the writer's throughput)."""

    __tablename__ = "samples"
    trial_id: Mapped[int] = mapped_column(
        ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True
    )
    tick: Mapped[int] = mapped_column(Integer, primary_key=True)
    t: Mapped[float] = mapped_column(Float)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    z: Mapped[float] = mapped_column(Float)
    yaw: Mapped[float] = mapped_column(Float)
    pitch: Mapped[float] = mapped_column(Float)
    roll: Mapped[float] = mapped_column(Float)
    vx: Mapped[float] = mapped_column(Float)
    vy: Mapped[float] = mapped_column(Float)
    vz: Mapped[float] = mapped_column(Float)
    yaw_rate: Mapped[float] = mapped_column(Float)
    steer_raw: Mapped[float] = mapped_column(Float)
    throttle_raw: Mapped[float] = mapped_column(Float)
    brake_raw: Mapped[float] = mapped_column(Float)
    steer: Mapped[float] = mapped_column(Float)
    throttle: Mapped[float] = mapped_column(Float)
    brake: Mapped[float] = mapped_column(Float)
    alpha: Mapped[float] = mapped_column(Float)
    phi_zpd: Mapped[float | None] = mapped_column(Float)
    collision: Mapped[bool] = mapped_column(Boolean)
    candidate: Mapped[int | None] = mapped_column(SmallInteger)
    goal_x: Mapped[float | None] = mapped_column(Float)
    goal_y: Mapped[float | None] = mapped_column(Float)


# The table and the row the writer writes (sample_row.py, which imports no database library)
# must agree: the same columns in the same order, and the binary COPY's types from the table's.
_COPY_TYPE = {Integer: "integer", SmallInteger: "int2", Float: "float8", Boolean: "bool"}
if SAMPLE_COLUMNS != tuple(c.name for c in Sample.__table__.columns) or PG_COPY_TYPES != tuple(
    _COPY_TYPE[type(c.type)] for c in Sample.__table__.columns
):  # fail at import
    raise RuntimeError(
        "SampleRow's fields and PG_COPY_TYPES must be the samples table's columns and their "
        "types, in order (server/storage/sample_row.py)"
    )


class PsnDecision(Base):
    """One PSN beam search (Eq. 2), as the runner saw it (`psn_core.BeamRecord`): per
    candidate its mean phi_zpd, its reward R and J (JSON lists, index = position in the beam;
    a non-finite value is null), the chosen position and the alpha' in effect. `tick` and `t`
    are those of the sample row of the tick the search was made on. Racing searches every
    replan (~0.5 s), parking once per trial. Written with the trial's end (`live._on_end`),
    one row per search: a few hundred per trial, far fewer than samples, so JSON lists cost
    nothing and leave the beam width free."""

    __tablename__ = "psn_decisions"
    trial_id: Mapped[int] = mapped_column(
        ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True
    )
    tick: Mapped[int] = mapped_column(Integer, primary_key=True)
    t: Mapped[float] = mapped_column(Float)
    chosen: Mapped[int] = mapped_column(SmallInteger)
    alpha: Mapped[float | None] = mapped_column(Float)
    phi_mean: Mapped[list[float | None]] = mapped_column(JSON)
    reward: Mapped[list[float | None]] = mapped_column(JSON)
    j: Mapped[list[float | None]] = mapped_column(JSON)
    goals: Mapped[list[list[float]] | None] = mapped_column(JSON)
    ids: Mapped[list[int] | None] = mapped_column(
        JSON, doc="Which candidate each is (racing: expert lap; parking: approach cell)."
    )


class Event(Base):
    """The append-only audit log: every change of a participant's state and every intervention."""

    __tablename__ = "events"
    id: Mapped[int] = mapped_column(BigInteger().with_variant(Integer, "sqlite"), primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(120))
    action: Mapped[str] = mapped_column(String(64), index=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id", ondelete="SET NULL"), index=True
    )
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id", ondelete="SET NULL"))
    payload: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class AppHost(Base):
    """An app host's lease (server/study/hosts.py): renewed by its heartbeat; a host whose
    lease has expired is dead to the others, which interrupt its running trials."""

    __tablename__ = "app_hosts"
    name: Mapped[str] = mapped_column(String(128), primary_key=True)
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    heartbeat_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    lease_until: Mapped[dt.datetime] = mapped_column(index=True)
    pid: Mapped[int | None] = mapped_column(Integer)
    version: Mapped[str | None] = mapped_column(String(32))


class QuestionnaireResponse(Base):
    __tablename__ = "questionnaire_responses"
    __table_args__ = (UniqueConstraint("participant_id", "item_id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    item_id: Mapped[str] = mapped_column(String(64))
    value_num: Mapped[float | None] = mapped_column(Float)
    value_text: Mapped[str | None] = mapped_column(Text)
    answered_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


SESSION_STATUSES = ("scheduled", "started", "completed", "missed")


class ParticipantSession(Base):
    """One session of a participant's protocol (server/study/sessions.py): session 1 from
    consent; each later one scheduled when the one before ended (its window: opens_at to
    closes_at, on the participant's study clock), then started, completed or missed. Times
    are UTC."""

    __tablename__ = "participant_sessions"
    __table_args__ = (UniqueConstraint("participant_id", "number"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    number: Mapped[int] = mapped_column(SmallInteger, doc="From 1, in protocol order.")
    status: Mapped[str] = mapped_column(String(16), doc="scheduled | started | completed | missed")
    opens_at: Mapped[dt.datetime | None] = mapped_column(doc="NULL for session 1 (consent).")
    closes_at: Mapped[dt.datetime | None] = mapped_column(index=True)
    started_at: Mapped[dt.datetime | None] = mapped_column()
    ended_at: Mapped[dt.datetime | None] = mapped_column(doc="Its last trial's end.")
    missed_at: Mapped[dt.datetime | None] = mapped_column(doc="The window's close, if missed.")
    completion_code: Mapped[str | None] = mapped_column(String(32))
    panel_params: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, doc="The panel link's parameters the participant came back with for it."
    )
    reminded_at: Mapped[dt.datetime | None] = mapped_column(doc="The last reminder e-mail.")
    reminders_sent: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ContactAddress(Base):
    """A participant's e-mail address for reminders, apart from the pseudonymous data: only
    where the protocol asks for one (`reminders.ask_email`), never exported or logged, deleted
    once no session is left to remind of, with the participant and with the study."""

    __tablename__ = "contact_addresses"
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), primary_key=True
    )
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    address: Mapped[str] = mapped_column(String(254))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ZpdArtifact(Base):
    """A phi_zpd estimator: versioned per task (0 = the one shipped with the code), identified
    by the SHA-256 of its canonical content, with its provenance and quality report."""

    __tablename__ = "zpd_artifacts"
    __table_args__ = (UniqueConstraint("task", "version"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    task: Mapped[str] = mapped_column(String(32))
    kind: Mapped[str] = mapped_column(String(32))
    version: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64), unique=True, doc="Of the canonical params.")
    features: Mapped[str] = mapped_column(String(64), doc="Feature set, e.g. linear:psn_park.")
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    blob: Mapped[bytes | None] = mapped_column(LargeBinary, doc="Weights, for torch models.")
    provenance: Mapped[dict[str, Any]] = mapped_column(JSON)
    report: Mapped[dict[str, Any] | None] = mapped_column(JSON, doc="The training's quality.")
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id", ondelete="SET NULL"), doc="A refit's participant."
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


SAMPLES_TRIAL_FK = "fk_samples_trial_id_trials"


def schema_comparison_filter(dialect: str) -> Callable[..., bool]:
    """Alembic autogenerate's `include_object` for a database of `dialect`: everything, except
    that on PostgreSQL the samples -> trials foreign key is enforced by triggers (migration
    0002), so its absence there is no drift."""

    def include(obj: Any, name: str | None, type_: str, reflected: bool, compare_to: Any) -> bool:
        return not (
            dialect == "postgresql"
            and type_ == "foreign_key_constraint"
            and name == SAMPLES_TRIAL_FK
        )

    return include
