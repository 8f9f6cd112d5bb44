"""learned strategy: model versions, and queries that belong to a condition

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 00:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "model_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("condition_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("family", sa.String(length=16), nullable=False),
        sa.Column("parameters", sa.JSON(), nullable=False),
        sa.Column("intervals", sa.JSON(), nullable=False),
        sa.Column("held_out", sa.JSON(), nullable=False),
        sa.Column("log_likelihood", sa.Double(), nullable=True),
        sa.Column("n_guesses", sa.Integer(), nullable=False),
        sa.Column("guesses", sa.JSON(), nullable=False),
        sa.Column("response_ids", sa.JSON(), nullable=False),
        sa.Column("withdrawn_guesses", sa.Integer(), nullable=False),
        sa.Column("target_table", sa.JSON(), nullable=False),
        sa.Column("success_rate", sa.Double(), nullable=True),
        sa.Column("mean_legibility", sa.Double(), nullable=True),
        sa.Column("mean_model_legibility", sa.Double(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["condition_id"], ["conditions.id"], name=op.f("fk_model_versions_condition_id_conditions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_versions")),
        sa.UniqueConstraint("condition_id", "version", name=op.f("uq_model_versions_condition_id_version")),
    )
    with op.batch_alter_table("model_versions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_model_versions_condition_id"), ["condition_id"], unique=False)
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("model_version_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_runs_model_version_id_model_versions"), "model_versions", ["model_version_id"], ["id"],
            ondelete="SET NULL",
        )
    with op.batch_alter_table("snippets", schema=None) as batch_op:
        batch_op.add_column(sa.Column("condition_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("query_score", sa.Double(), nullable=True))
        batch_op.add_column(sa.Column("chosen_by_version_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_snippets_condition_id_conditions"), "conditions", ["condition_id"], ["id"],
            ondelete="CASCADE",
        )  # fmt: skip
        batch_op.create_foreign_key(
            batch_op.f("fk_snippets_chosen_by_version_id_model_versions"), "model_versions",
            ["chosen_by_version_id"], ["id"], ondelete="SET NULL",
        )  # fmt: skip


def downgrade() -> None:
    with op.batch_alter_table("snippets", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_snippets_chosen_by_version_id_model_versions"), type_="foreignkey")
        batch_op.drop_constraint(batch_op.f("fk_snippets_condition_id_conditions"), type_="foreignkey")
        batch_op.drop_column("chosen_by_version_id")
        batch_op.drop_column("query_score")
        batch_op.drop_column("condition_id")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_runs_model_version_id_model_versions"), type_="foreignkey")
        batch_op.drop_column("model_version_id")
    with op.batch_alter_table("model_versions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_model_versions_condition_id"))
    op.drop_table("model_versions")
