"""``GET /api/v1/ready``: whether this server can serve, for a load balancer or a service
manager (``/api/v1/health`` only says the process answers).

Ready means the database answers and its schema is the one this code expects (Alembic's
head): a server started on a database another release migrated, or whose database went
away, is taken out of rotation instead of answering errors. It is polled, so it costs one
statement: the head revision is read from the migration scripts once.
"""

from __future__ import annotations

from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from server.db import READ_ONLY, Database
from server.migrate import head_revision
from server.storage import first_line

_REVISION = text("SELECT version_num FROM alembic_version")


def not_ready_because(*, db: Database) -> str | None:
    """Why this server is not ready (None: it is)."""
    head = head_revision()
    try:
        # read-only: on SQLite a deferred BEGIN that takes no lock, never the writers' BEGIN IMMEDIATE
        with db.engine.connect().execution_options(**{READ_ONLY: True}) as connection:
            found = sorted(connection.execute(_REVISION).scalars())
    except DBAPIError as exc:
        reason = first_line(exc.orig)
        if "no such table" in reason or "does not exist" in reason:
            return f"the database was never migrated (no alembic_version table), head is {head}"
        return f"database unreachable: {reason}"
    if found != [head]:
        return f"the database is at revision {', '.join(found) or 'none'}, head is {head}"
    return None
