"""snippets lose reused_from_id: never written (a reused prefix is the same snippet, applied to
another run by its feedback rows)

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 03:20:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_FOREIGN_KEY = "fk_snippets_reused_from_id_snippets"


def upgrade() -> None:
    with op.batch_alter_table("snippets") as batch:
        batch.drop_constraint(_FOREIGN_KEY, type_="foreignkey")
        batch.drop_column("reused_from_id")


def downgrade() -> None:
    with op.batch_alter_table("snippets") as batch:
        batch.add_column(sa.Column("reused_from_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(_FOREIGN_KEY, "snippets", ["reused_from_id"], ["id"], ondelete="SET NULL")
