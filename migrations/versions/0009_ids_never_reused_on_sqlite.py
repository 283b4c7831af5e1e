"""SQLite: ids never reused (AUTOINCREMENT on every table with an integer id)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-24 05:00:00

Without AUTOINCREMENT, SQLite gives a new row the largest id in use plus one: once the
participant with the newest trials is deleted (server/study/scrub.py), the next trial takes
their trial's id, and an id in an earlier export names another person's trial. With
AUTOINCREMENT, SQLite keeps each table's highest id ever given in `sqlite_sequence` and never
goes below it. SQLite can only add the keyword by rebuilding the table (batch mode: copy, drop,
rename); `migrations/env.py` turns foreign keys off for the rebuild, so dropping the old table
cascades to nothing, and checks them afterwards. PostgreSQL's sequences never reuse a value:
nothing changes there.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

# Every table whose primary key is one integer id (the others are keyed by their trial or host).
TABLES = (
    "studies",
    "experimenters",
    "admin_sessions",
    "participants",
    "trials",
    "events",
    "questionnaire_responses",
    "participant_sessions",
    "zpd_artifacts",
)


def _rebuild(autoincrement: bool) -> None:
    bind = op.get_bind()
    if bind.dialect.name != "sqlite":
        return
    for table in TABLES:
        top = bind.execute(sa.text(f"SELECT max(id) FROM {table}")).scalar()
        with op.batch_alter_table(
            table, recreate="always", table_kwargs={"sqlite_autoincrement": autoincrement}
        ):
            pass
        if autoincrement and top is not None:  # the ids given so far count as given
            bind.execute(
                sa.text("INSERT INTO sqlite_sequence (name, seq) VALUES (:t, :s)"),
                {"t": table, "s": int(top)},
            )


def upgrade() -> None:
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
