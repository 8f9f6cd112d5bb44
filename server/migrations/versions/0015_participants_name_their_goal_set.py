"""participants name their goal set: the goals shown, sorted, as text ("0,2"), so that a
judgement study with shown_goals balances each trajectory's prefixes within each set; filled
in from each participant's goal order

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-24 19:00:00
"""

import json
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0015"
down_revision: str | None = "0014"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_participants = sa.table(
    "participants", sa.column("id", sa.Integer()), sa.column("goal_order", sa.JSON()),
    sa.column("goal_set", sa.String(64)),
)  # fmt: skip


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("goal_set", sa.String(length=64), nullable=True))
    bind = op.get_bind()
    rows = bind.execute(sa.select(_participants.c.id, _participants.c.goal_order)).all()
    for participant_id, order in rows:
        goals = json.loads(order) if isinstance(order, str) else order
        key = ",".join(str(g) for g in sorted(goals))  # as server.participants.identity.goal_set_key
        bind.execute(sa.update(_participants).where(_participants.c.id == participant_id).values(goal_set=key))
    with op.batch_alter_table("participants") as batch:
        batch.alter_column("goal_set", existing_type=sa.String(length=64), nullable=False)


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("goal_set")
