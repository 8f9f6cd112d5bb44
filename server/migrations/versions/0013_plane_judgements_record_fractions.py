"""plane judgements record fractions: a judgement snippet keeps the fraction of its trajectory
it shows, and an answer the fraction of the trajectory the participant saw (stop mode: where
they stopped it), so planes (whose prefixes are not a number of steps) and grids are read alike

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24 12:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("snippets") as batch:
        batch.add_column(sa.Column("fraction", sa.Double(), nullable=True))
    with op.batch_alter_table("responses") as batch:
        batch.add_column(sa.Column("fraction_shown", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("responses") as batch:
        batch.drop_column("fraction_shown")
    with op.batch_alter_table("snippets") as batch:
        batch.drop_column("fraction")
