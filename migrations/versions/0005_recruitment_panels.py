"""recruitment panels: participants' panel identifiers, a study's open link, withdrawal

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-21 15:00:00
"""

from __future__ import annotations

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
