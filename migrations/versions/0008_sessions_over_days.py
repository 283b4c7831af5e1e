"""sessions over days: participant sessions, reminder addresses, trial sessions, bot clocks

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-24 02:00:00

`participant_sessions`: one row per session of a participant's protocol (server/study/
sessions.py): its window (opens_at, closes_at), when it started and ended or that it was
missed, its completion code, the panel parameters the participant came back with, and the
reminders sent. Participants who consented before this revision get their first session's
row here (started at consent; completed if they finished).

`contact_addresses`: e-mail addresses for reminders, apart from the pseudonymous data (only
where a protocol asks for one); gone with the participant and with the study.

`trials.session`: the protocol session of the trial (1 for the trials recorded before).
`participants.clock_offset_s`: a bot participant's own clock (server/study/clock.py).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "participant_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("number", sa.SmallInteger(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("opens_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("closes_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("missed_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("completion_code", sa.String(length=32), nullable=True),
        sa.Column("panel_params", sa.JSON(), nullable=True),
        sa.Column("reminded_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("reminders_sent", sa.Integer(), server_default="0", nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_participant_sessions_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_participant_sessions_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participant_sessions")),
        sa.UniqueConstraint(
            "participant_id", "number", name=op.f("uq_participant_sessions_participant_id")
        ),
    )
    op.create_index(
        op.f("ix_participant_sessions_participant_id"), "participant_sessions", ["participant_id"]
    )
    op.create_index(op.f("ix_participant_sessions_study_id"), "participant_sessions", ["study_id"])
    op.create_index(
        op.f("ix_participant_sessions_closes_at"), "participant_sessions", ["closes_at"]
    )
    op.create_table(
        "contact_addresses",
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("address", sa.String(length=254), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_contact_addresses_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_contact_addresses_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("participant_id", name=op.f("pk_contact_addresses")),
    )
    op.create_index(op.f("ix_contact_addresses_study_id"), "contact_addresses", ["study_id"])
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("session", sa.SmallInteger(), nullable=True))
    with op.batch_alter_table("participants") as batch:
        batch.add_column(
            sa.Column("clock_offset_s", sa.Float(), server_default="0", nullable=False)
        )
    conn = op.get_bind()
    conn.execute(sa.text("UPDATE trials SET session = 1"))
    # the first session of everyone who consented already (one-sitting protocols: their only)
    conn.execute(
        sa.text(
            "INSERT INTO participant_sessions (participant_id, study_id, number, status, "
            "started_at, ended_at, completion_code, reminders_sent, created_at) "
            "SELECT id, study_id, 1, CASE WHEN status = 'completed' THEN 'completed' "
            "ELSE 'started' END, consent_at, CASE WHEN status = 'completed' THEN finished_at "
            "END, CASE WHEN status = 'completed' THEN completion_code END, 0, consent_at "
            "FROM participants WHERE consent_at IS NOT NULL"
        )
    )


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("clock_offset_s")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("session")
    op.drop_index(op.f("ix_contact_addresses_study_id"), table_name="contact_addresses")
    op.drop_table("contact_addresses")
    op.drop_index(op.f("ix_participant_sessions_closes_at"), table_name="participant_sessions")
    op.drop_index(op.f("ix_participant_sessions_study_id"), table_name="participant_sessions")
    op.drop_index(op.f("ix_participant_sessions_participant_id"), table_name="participant_sessions")
    op.drop_table("participant_sessions")
