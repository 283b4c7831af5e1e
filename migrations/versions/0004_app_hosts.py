"""app_hosts (leases) and the host of every trial and participant: several app hosts share one
database (docs/scaling.md)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-21 10:00:00

A host's start-up sweep interrupts only its own running trials (`trials.host`); a host whose
lease in `app_hosts` has expired is taken for dead and its running trials are interrupted by
the others. Rows written before this migration have no host: they belong to whichever host
sweeps first (there was only one).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "app_hosts",
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("lease_until", sa.DateTime(timezone=True), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=True),
        sa.Column("version", sa.String(length=32), nullable=True),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_app_hosts")),
    )
    op.create_index(op.f("ix_app_hosts_lease_until"), "app_hosts", ["lease_until"])
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("host", sa.String(length=128), nullable=True))
        batch.create_index(batch.f("ix_trials_host"), ["host"])
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("host", sa.String(length=128), nullable=True))
        # several hosts may add participants at once: each position of the assignment once
        batch.create_unique_constraint(
            batch.f("uq_participants_assignment_index"), ["assignment_index", "study_id"]
        )


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(batch.f("uq_participants_assignment_index"), type_="unique")
        batch.drop_column("host")
    with op.batch_alter_table("trials") as batch:
        batch.drop_index(batch.f("ix_trials_host"))
        batch.drop_column("host")
    op.drop_index(op.f("ix_app_hosts_lease_until"), table_name="app_hosts")
    op.drop_table("app_hosts")
