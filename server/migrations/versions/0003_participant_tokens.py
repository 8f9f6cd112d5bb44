"""several bearer tokens per participation (one per device); withdrawn guesses per snippet

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14 23:55:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "participant_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_participant_tokens_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participant_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_participant_tokens_token_hash")),
    )
    with op.batch_alter_table("participant_tokens", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_participant_tokens_participant_id"), ["participant_id"], unique=False
        )
    # every token handed out so far keeps working
    op.execute(
        "INSERT INTO participant_tokens (participant_id, token_hash, created_at) "
        "SELECT id, token_hash, consented_at FROM participants"
    )
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_constraint("uq_participants_token_hash", type_="unique")
        batch_op.drop_column("token_hash")
    with op.batch_alter_table("snippets", schema=None) as batch_op:
        batch_op.add_column(sa.Column("withdrawn_guesses", sa.Integer(), server_default="0", nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("snippets", schema=None) as batch_op:
        batch_op.drop_column("withdrawn_guesses")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("token_hash", sa.String(length=64), nullable=True))
    # the newest token of each participation becomes its only one
    op.execute(
        "UPDATE participants SET token_hash = (SELECT t.token_hash FROM participant_tokens t "
        "WHERE t.participant_id = participants.id ORDER BY t.id DESC LIMIT 1)"
    )
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.alter_column("token_hash", existing_type=sa.String(length=64), nullable=False)
        batch_op.create_unique_constraint("uq_participants_token_hash", ["token_hash"])
    with op.batch_alter_table("participant_tokens", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_participant_tokens_participant_id"))
    op.drop_table("participant_tokens")
