"""client conditions: what the participant's machine measured, per trial

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-21 16:00:00
"""

from __future__ import annotations

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
