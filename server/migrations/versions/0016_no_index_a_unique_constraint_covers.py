"""no index that a unique constraint already covers: responses.participant_id (the unique
(participant_id, response_id) starts with it) and runs.condition_id (the unique
(condition_id, index) does), each one more B-tree written at every answer or run for nothing

Revision ID: 0016
Revises: 0015
Create Date: 2026-12-24 21:00:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0016"
down_revision: str | None = "0015"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.drop_index("ix_responses_participant_id", table_name="responses")
    op.drop_index("ix_runs_condition_id", table_name="runs")


def downgrade() -> None:
    op.create_index("ix_runs_condition_id", "runs", ["condition_id"])
    op.create_index("ix_responses_participant_id", "responses", ["participant_id"])
