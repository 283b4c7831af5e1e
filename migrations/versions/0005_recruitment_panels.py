"""recruitment panels: participants' panel identifiers, a study's open link, withdrawal

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-21 15:00:00

`studies.link_token`: the open link /s/{token} of a study whose protocol has a `recruitment`
section (studies made before have none: their protocols had no such section). Participants
get the panel, its participant identifier (unique within a study, so that reopening the
panel's link finds the same place), the kept link parameters, and when they withdrew.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("link_token", sa.String(length=64), nullable=True))
        batch.create_unique_constraint(batch.f("uq_studies_link_token"), ["link_token"])
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("panel", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("panel_pid", sa.String(length=128), nullable=True))
        batch.add_column(sa.Column("panel_params", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("withdrawn_at", sa.DateTime(timezone=True), nullable=True))
        batch.create_unique_constraint(
            batch.f("uq_participants_study_id"), ["study_id", "panel_pid"]
        )


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(batch.f("uq_participants_study_id"), type_="unique")
        batch.drop_column("withdrawn_at")
        batch.drop_column("panel_params")
        batch.drop_column("panel_pid")
        batch.drop_column("panel")
    with op.batch_alter_table("studies") as batch:
        batch.drop_constraint(batch.f("uq_studies_link_token"), type_="unique")
        batch.drop_column("link_token")
