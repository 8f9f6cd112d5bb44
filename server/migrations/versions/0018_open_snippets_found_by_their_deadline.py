"""open snippets found by their deadline: the background worker looks for the open snippets
whose deadline passed twice a second, and without an index read every snippet of the database
to find them (9,000 snippets after a 15-second benchmark; a study makes one an answer).
Partial, on the open snippets that have a deadline: studies without deadlines add nothing
to it, and a snippet leaves it when it is resolved

Revision ID: 0018
Revises: 0017
Create Date: 2026-12-25 03:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from server.driver import sql_literal
from server.enums import SnippetStatus

revision: str = "0018"
down_revision: str | None = "0017"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: As the model names it (``server.models.OPEN_WITH_A_DEADLINE``): a state by its enum.
WHERE = f"status = {sql_literal(SnippetStatus.OPEN)} AND deadline_at IS NOT NULL"


def upgrade() -> None:
    where = sa.text(WHERE)
    op.create_index("ix_snippets_deadline", "snippets", ["deadline_at"], sqlite_where=where, postgresql_where=where)


def downgrade() -> None:
    op.drop_index("ix_snippets_deadline", table_name="snippets")
