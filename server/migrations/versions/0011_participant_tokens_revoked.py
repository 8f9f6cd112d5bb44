"""participant tokens revoked: a withdrawal revokes every token of the participation, and each
later request with one is answered 410 withdrawn

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-20 09:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("participant_tokens", schema=None) as batch_op:
        batch_op.add_column(sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True))
    # the participations withdrawn before: their tokens are revoked as of now
    op.execute(
        "UPDATE participant_tokens SET revoked_at = CURRENT_TIMESTAMP WHERE participant_id IN "
        "(SELECT id FROM participants WHERE status = 'withdrawn')"
    )


def downgrade() -> None:
    with op.batch_alter_table("participant_tokens", schema=None) as batch_op:
        batch_op.drop_column("revoked_at")
