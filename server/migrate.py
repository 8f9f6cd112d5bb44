"""Bring a database to the newest schema (Alembic), as ``legibility serve`` does at start."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.script import ScriptDirectory

# alembic.ini and migrations/ ship inside the package, so an installed copy finds them.
HERE = Path(__file__).resolve().parent


def alembic_config(url: str) -> Config:
    config = Config(str(HERE / "alembic.ini"))
    config.set_main_option("script_location", str(HERE / "migrations"))
    config.attributes["url"] = url
    return config


def upgrade(url: str, revision: str = "head") -> None:
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    command.downgrade(alembic_config(url), revision)


@lru_cache(maxsize=1)
def head_revision() -> str:
    """The newest migration's revision, read once: the scripts ship with the package and do
    not change while it runs (``GET /api/v1/ready`` compares the database's with it)."""
    head = ScriptDirectory(str(HERE / "migrations")).get_current_head()
    assert head is not None  # the package ships its migrations
    return head
