"""psn_decisions: every PSN beam search of a trial (J terms per candidate, the choice)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 10:00:00

One row per beam search (racing: every replan, ~0.5 s; parking: once per trial), written with
the trial's end. A real foreign key with ON DELETE CASCADE on both engines: the rows are few
(hundreds per trial), so the per-row check that migration 0002 removed for samples costs
nothing here.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "psn_decisions",
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("tick", sa.Integer(), nullable=False),
        sa.Column("t", sa.Float(), nullable=False),
        sa.Column("chosen", sa.SmallInteger(), nullable=False),
        sa.Column("alpha", sa.Float(), nullable=True),
        sa.Column("phi_mean", sa.JSON(), nullable=False),
        sa.Column("reward", sa.JSON(), nullable=False),
        sa.Column("j", sa.JSON(), nullable=False),
        sa.Column("goals", sa.JSON(), nullable=True),
        sa.Column("ids", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(
            ["trial_id"],
            ["trials.id"],
            name=op.f("fk_psn_decisions_trial_id_trials"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("trial_id", "tick", name=op.f("pk_psn_decisions")),
    )


def downgrade() -> None:
    op.drop_table("psn_decisions")
