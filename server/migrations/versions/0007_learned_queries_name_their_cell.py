"""learned queries name the cell they ask about (nobody is asked twice about one cell)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15 04:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("snippets") as batch:
        batch.add_column(sa.Column("query_cell", sa.Integer(), nullable=True))
    # queries stored before: the cell their prefix ends on is in their cells, which SQL cannot
    # index portably; they keep NULL and are told apart by row, as before


def downgrade() -> None:
    with op.batch_alter_table("snippets") as batch:
        batch.drop_column("query_cell")
