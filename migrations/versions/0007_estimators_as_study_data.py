"""estimators as study data: content hashes, quality reports, frozen per study, per trial

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24 01:00:00

`zpd_artifacts.sha256`: the SHA-256 of the estimator's canonical content (its `to_dict()` as
sorted, compact JSON: `server.assist.zpd.content_sha256`), unique: one estimator is one row
whatever its version. `features`: the feature set it was fitted on (e.g. `linear:psn_park`),
which a protocol's task must match. `report`: the training's quality report (held-out errors
by participant, counts, the share of states with phi > 0). `participant_id`: set on a
refit made for one participant during a study (Algorithm 1's UpdateZPD). Rows stored before
get their hash and feature set here.

`studies.estimators`: the artifact each assisted mode runs with, frozen when the study is
created ({mode: {sha256, version}}). `trials.estimator_sha256` / `estimator_version`: the one a
trial ran with. `participants.estimator_sha256`: the participant's refitted estimator, if
any (NULL: the study's).
"""

from __future__ import annotations

import json

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    from server.assist.zpd import content_sha256, feature_set

    with op.batch_alter_table("zpd_artifacts") as batch:
        batch.add_column(sa.Column("sha256", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("features", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("report", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("participant_id", sa.Integer(), nullable=True))
    conn = op.get_bind()
    rows = conn.execute(sa.text("SELECT id, params FROM zpd_artifacts")).all()
    for rid, params in rows:
        p = params if isinstance(params, dict) else json.loads(params)
        conn.execute(
            sa.text("UPDATE zpd_artifacts SET sha256 = :h, features = :f WHERE id = :i"),
            {"h": content_sha256(p), "f": feature_set(p), "i": rid},
        )
    with op.batch_alter_table("zpd_artifacts") as batch:
        batch.alter_column("sha256", existing_type=sa.String(length=64), nullable=False)
        batch.alter_column("features", existing_type=sa.String(length=64), nullable=False)
        batch.create_unique_constraint(batch.f("uq_zpd_artifacts_sha256"), ["sha256"])
        batch.create_foreign_key(
            batch.f("fk_zpd_artifacts_participant_id_participants"),
            "participants",
            ["participant_id"],
            ["id"],
            ondelete="SET NULL",
        )
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("estimators", sa.JSON(), nullable=True))
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("estimator_sha256", sa.String(length=64), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("estimator_sha256", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("estimator_version", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("estimator_version")
        batch.drop_column("estimator_sha256")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("estimator_sha256")
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("estimators")
    with op.batch_alter_table("zpd_artifacts") as batch:
        batch.drop_constraint(
            batch.f("fk_zpd_artifacts_participant_id_participants"), type_="foreignkey"
        )
        batch.drop_constraint(batch.f("uq_zpd_artifacts_sha256"), type_="unique")
        batch.drop_column("participant_id")
        batch.drop_column("report")
        batch.drop_column("features")
        batch.drop_column("sha256")
