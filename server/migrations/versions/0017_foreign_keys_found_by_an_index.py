"""every foreign key found by an index: feedback.snippet_id (a withdrawal flags the rows that
applied a guess; a deleted snippet nulls them), snippets.condition_id and
snippets.chosen_by_version_id (a condition's learned queries; a deleted condition or model
version), runs.model_version_id (a deleted model version). Without them each of those reads
the whole child table, under the write lock: with 375,000 feedback rows a withdrawal of 50
answers took 1.1 s and replacing a draft of 200 snippets 12 s. Partial (the column not
NULL): the rows the participant loop writes most (the fallback observer's feedback, every-step
snippets) carry NULL there and add nothing to them

Revision ID: 0017
Revises: 0016
Create Date: 2026-12-24 23:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0017"
down_revision: str | None = "0016"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: (index, table, column): each partial, on the rows where the column is set.
INDEXES = (
    ("ix_feedback_snippet_id", "feedback", "snippet_id"),
    ("ix_snippets_condition_id", "snippets", "condition_id"),
    ("ix_snippets_chosen_by_version_id", "snippets", "chosen_by_version_id"),
    ("ix_runs_model_version_id", "runs", "model_version_id"),
)


def upgrade() -> None:
    for name, table, column in INDEXES:
        where = sa.text(f"{column} IS NOT NULL")
        op.create_index(name, table, [column], sqlite_where=where, postgresql_where=where)


def downgrade() -> None:
    for name, table, _ in reversed(INDEXES):
        op.drop_index(name, table_name=table)
