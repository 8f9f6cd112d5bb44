"""assignment indexes for the participant loop: running leases counted from the index alone; no participant_id index, which (participant_id, status) covers

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-15 08:40:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # every task handed out wrote one more index entry than its lookups need
    op.drop_index("ix_assignments_participant_id", table_name="assignments")
    # choosing the next task counts each open snippet's running leases: without expires_at in
    # the index, every lease counted was read from the table
    op.create_index("ix_assignments_snippet_lease", "assignments", ["snippet_id", "status", "expires_at"])
    op.drop_index("ix_assignments_snippet_status", table_name="assignments")


def downgrade() -> None:
    op.create_index("ix_assignments_snippet_status", "assignments", ["snippet_id", "status"])
    op.drop_index("ix_assignments_snippet_lease", table_name="assignments")
    op.create_index("ix_assignments_participant_id", "assignments", ["participant_id"])
