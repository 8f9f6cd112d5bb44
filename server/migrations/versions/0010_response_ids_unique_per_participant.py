"""response ids unique per participant: another participant's id is no conflict (and no answer
tells a stranger that an id exists)

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-20 09:00:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("responses", schema=None) as batch_op:
        batch_op.drop_constraint("uq_responses_response_id", type_="unique")
        batch_op.create_unique_constraint(
            "uq_responses_participant_id_response_id", ["participant_id", "response_id"]
        )


def downgrade() -> None:
    # fails if two participants used one id since: their answers cannot both keep it
    with op.batch_alter_table("responses", schema=None) as batch_op:
        batch_op.drop_constraint("uq_responses_participant_id_response_id", type_="unique")
        batch_op.create_unique_constraint("uq_responses_response_id", ["response_id"])
