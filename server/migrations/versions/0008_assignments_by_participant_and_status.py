"""a participant's running lease is found by index (the participant loop asks at every task)

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-15 06:40:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # without it, finding a participant's running lease reads every task they ever had
    op.create_index("ix_assignments_participant_status", "assignments", ["participant_id", "status"])


def downgrade() -> None:
    op.drop_index("ix_assignments_participant_status", table_name="assignments")
