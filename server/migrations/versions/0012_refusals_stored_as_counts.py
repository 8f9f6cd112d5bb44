"""refusals stored as counts: one row per study and day (UTC) with the number of declined
consents, not one row per refusal; the rows there were are folded into their days' counts

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-20 10:00:00
"""

from collections.abc import Sequence
from datetime import UTC, datetime, time

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "refusal_counts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("day", sa.Date(), nullable=False),
        sa.Column("refusals", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_refusal_counts_study_id_studies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_refusal_counts")),
        sa.UniqueConstraint("study_id", "day", name=op.f("uq_refusal_counts_study_id_day")),
    )
    # SQLite keeps a time as naive UTC text, PostgreSQL as a timestamp with a zone
    postgres = op.get_bind().dialect.name == "postgresql"
    day = "CAST(at AT TIME ZONE 'UTC' AS DATE)" if postgres else "date(at)"
    op.execute(
        f"INSERT INTO refusal_counts (study_id, day, refusals) "
        f"SELECT study_id, {day}, count(*) FROM refusals GROUP BY study_id, {day}"
    )
    with op.batch_alter_table("refusals", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_refusals_study_id"))
    op.drop_table("refusals")


def downgrade() -> None:
    refusals = op.create_table(
        "refusals",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["study_id"], ["studies.id"], name=op.f("fk_refusals_study_id_studies"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_refusals")),
    )
    with op.batch_alter_table("refusals", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_refusals_study_id"), ["study_id"], unique=False)
    # each count back as that many rows at its day's midnight (the times were not kept)
    counts = sa.table("refusal_counts", sa.column("study_id"), sa.column("day", sa.Date()), sa.column("refusals"))
    rows = [
        {"study_id": study_id, "at": datetime.combine(day, time(), tzinfo=UTC)}
        for study_id, day, n in op.get_bind().execute(sa.select(counts.c.study_id, counts.c.day, counts.c.refusals))
        for _ in range(n)
    ]
    if rows:
        op.bulk_insert(refusals, rows)
    op.drop_table("refusal_counts")
