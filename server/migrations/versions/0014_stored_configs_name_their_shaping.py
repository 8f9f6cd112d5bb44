"""stored learning configs name their shaping: a study stored without parameters.shaping
was created when the paper's form was every condition's default, so it is written in as
"paper" (a new study's default form was then cost for every condition; it is now each
observer's, legibility.parameters.default_shaping)

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24 12:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_studies = sa.table("studies", sa.column("id", sa.Integer()), sa.column("config", sa.JSON()))


def upgrade() -> None:
    bind = op.get_bind()
    # learning studies and simulate --db's (their configs are learning configs too)
    for study_id, config in bind.execute(sa.select(_studies.c.id, _studies.c.config)).all():
        parameters = config.get("parameters") or {}
        if config.get("kind") != "learning" or "shaping" in parameters:
            continue
        config = {**config, "parameters": {**parameters, "shaping": "paper"}}
        bind.execute(sa.update(_studies).where(_studies.c.id == study_id).values(config=config))


def downgrade() -> None:
    pass  # "paper" written in is what the older code read a missing shaping as
