"""client conditions: what the participant's machine measured, per trial

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-21 16:00:00

`participants.system_check`: the page's system check before consent (WebGL, render-test frame
rate, WebSocket round trip, window, gamepads), the thresholds it was held to and the outcome
(passed | allowed | excluded, with the screen-out code). `trials.client`: the client
conditions the page measured during the trial (frame rate, input-to-pose latency, control
messages not delivered, focus and visibility losses, window, user agent). Both JSON
(server/study/client_conditions.py defines them); NULL = nothing reported (API clients, bots,
rows written before this migration).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("system_check", sa.JSON(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("client", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("client")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("system_check")
