"""The participant loop's statements, on the database driver's own connection.

An answer runs about twenty statements, and SQLAlchemy Core's own work on each is
several times the driver's (benchmarks/README.md, "Why the hot path is written as it
is"). So the loop's statements are written by hand, once: ``:name`` parameters (psycopg gets ``%(name)s``), row
locks only where PostgreSQL needs them (SQLite holds the database lock from
``BEGIN IMMEDIATE``). They run on the connection of the caller's session, inside its
transaction. Values are bound as SQLAlchemy stores them, so the ORM, the export and
the analysis read these rows unchanged: datetimes as UTC text on SQLite, JSON as
text, enums as their values.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any, NoReturn

from sqlalchemy import Connection
from sqlalchemy.exc import DBAPIError, StatementError
from sqlalchemy.orm import Session

#: ``Session.info`` key of the driver a session was given (``Driver.of``).
DRIVER = "legibility_driver"

#: The drivers whose errors ``Driver`` turns into SQLAlchemy's (by their module).
_DRIVERS = {"sqlite3", "psycopg"}

_NAMED = re.compile(r"(?<![:\w]):([A-Za-z_]\w*)")

Params = Mapping[str, Any]


class Sql:
    """One hand-written statement, in SQLite's and psycopg's parameter styles.

    ``locks`` is appended on PostgreSQL only (``FOR UPDATE`` and the like). A ``positional``
    statement takes its values as a sequence, in the order of its ``?`` marks (psycopg gets
    ``%s``): what ``InsertRows`` writes for many rows, without building a dict per row for the
    driver to read by name. A ``returning_id`` INSERT is run
    by ``Driver.insert_id``.
    """

    __slots__ = ("postgres", "sqlite")

    def __init__(self, text: str, *, locks: str = "", positional: bool = False, returning_id: bool = False) -> None:
        if "%" in text:
            raise ValueError("Sql: write no '%' (psycopg reads it as a placeholder)")
        self.sqlite = " ".join(text.split())
        if positional:
            if _NAMED.search(self.sqlite):
                raise ValueError("Sql: a positional statement takes '?' marks, not :name parameters")
            self.postgres = self.sqlite.replace("?", "%s")
        else:
            if "?" in self.sqlite:
                raise ValueError("Sql: '?' marks are for a positional statement (positional=True)")
            self.postgres = _NAMED.sub(r"%(\1)s", self.sqlite)
        self.postgres += f" {locks}" if locks else ""
        if returning_id:  # a one-row INSERT whose id Driver.insert_id reads
            self.postgres += " RETURNING id"


@dataclass(frozen=True)
class Driver:
    """The DBAPI connection under a session, and how to bind values for it."""

    connection: Any
    postgres: bool

    @classmethod
    def of(cls, session: Session) -> Driver:
        """The driver under the session's connection (one the session was given, if any:
        ``Database.run`` hands each unit of work its driver this way, so that a unit that
        never uses the ORM never starts the session's own bookkeeping)."""
        given: Driver | None = session.info.get(DRIVER)
        if given is not None:
            return given
        connection = session.connection()
        return cls.of_connection(connection)

    @classmethod
    def of_connection(cls, connection: Connection) -> Driver:
        return cls(connection.connection.driver_connection, connection.dialect.name == "postgresql")

    def _text(self, sql: Sql) -> str:
        return sql.postgres if self.postgres else sql.sqlite

    # Each call catches the driver's error itself, in a plain try (no context manager: the
    # loop runs these for every statement).
    def one(self, sql: Sql, params: Params) -> tuple[Any, ...] | None:
        try:
            row: tuple[Any, ...] | None = self.connection.execute(self._text(sql), params).fetchone()
        except Exception as exc:
            self._raise(exc, sql=sql, params=params)
        return row

    def all(self, sql: Sql, params: Params) -> list[tuple[Any, ...]]:
        try:
            rows: list[tuple[Any, ...]] = self.connection.execute(self._text(sql), params).fetchall()
        except Exception as exc:
            self._raise(exc, sql=sql, params=params)
        return rows

    def run(self, sql: Sql, params: Params | Sequence[Any]) -> None:
        """``sql`` with named ``params``, or (a ``positional`` statement) a sequence of values."""
        try:
            self.connection.execute(self._text(sql), params)
        except Exception as exc:
            self._raise(exc, sql=sql, params=params)

    def many(self, sql: Sql, rows: Sequence[Params] | Sequence[tuple[Any, ...]]) -> None:
        """``sql`` once per row: dicts for a named statement, tuples for a positional one."""
        if rows:
            try:
                self.connection.cursor().executemany(self._text(sql), rows)
            except Exception as exc:
                self._raise(exc, sql=sql, params=rows)

    def insert_id(self, sql: Sql, params: Params) -> int:
        """The id of the row that ``sql``, a one-row INSERT made with ``returning_id``, inserts:
        PostgreSQL's ``RETURNING id``, SQLite's ``lastrowid`` (there a RETURNING clause is the
        slower way to the same id)."""
        try:
            cursor = self.connection.execute(self._text(sql), params)
            found = cursor.fetchone()[0] if self.postgres else cursor.lastrowid
        except Exception as exc:
            self._raise(exc, sql=sql, params=params)
        return int(found)

    def insert_id_if(self, sql: Sql, params: Params) -> int | None:
        """SQLite: ``insert_id`` of an ``INSERT ... SELECT`` that inserts one row or none, None for
        none (``lastrowid`` would still be the last row inserted before). On PostgreSQL the caller
        looks the row up first instead (``server.runs.service``: PostgreSQL would type such a
        SELECT's parameters as text, which a JSON column does not take)."""
        if self.postgres:
            raise RuntimeError("Driver.insert_id_if runs SQLite's statement only")
        try:
            cursor = self.connection.execute(sql.sqlite, params)
            found = cursor.lastrowid if cursor.rowcount == 1 else None
        except Exception as exc:
            self._raise(exc, sql=sql, params=params)
        return None if found is None else int(found)

    def insert(self, insert: InsertRows, rows: Sequence[tuple[Any, ...]]) -> None:
        """``insert`` of these rows (tuples in its columns' order), ``insert.batch`` rows a statement."""
        batch = insert.batch
        for start in range(0, len(rows), batch):
            part = rows[start : start + batch]
            sql = insert.statement(len(part))
            try:
                self.connection.execute(self._text(sql), [value for row in part for value in row])
            except Exception as exc:
                self._raise(exc, sql=sql, params=part)

    def _raise(self, exc: Exception, *, sql: Sql, params: Any) -> NoReturn:
        """The driver's errors as SQLAlchemy raises them (``IntegrityError``, ``OperationalError``
        ...), so that the app answers them as it does the ORM's: a lost race 409, a lock wait
        past its timeout 503 busy. Any other exception is raised as it is."""
        if isinstance(exc, StatementError) or type(exc).__module__.split(".")[0] not in _DRIVERS:
            raise exc
        raise DBAPIError.instance(self._text(sql), params, exc, Exception) from exc

    # -------------------------------------------------------------- values
    def time(self, moment: datetime | None) -> Any:
        """A datetime as the column stores it (SQLite: naive UTC text, like SQLAlchemy's)."""
        if moment is None or self.postgres:
            return moment
        # a unit of work binds its one ``now`` several times: the last one's text is kept
        last = _last_time
        if last[0] is moment:
            return last[1]
        if moment.tzinfo is UTC:  # utcnow()'s: its text less the "+00:00" (one call, not three)
            text = moment.isoformat(" ", "microseconds")[:-6]
        else:
            text = moment.astimezone(UTC).replace(tzinfo=None).isoformat(" ", "microseconds")
        _remember_time(moment, text)
        return text

    @staticmethod
    def read_time(value: Any) -> datetime:
        """A stored datetime, timezone-aware (SQLite gives text without a zone: UTC)."""
        moment = datetime.fromisoformat(value) if isinstance(value, str) else value
        assert isinstance(moment, datetime)
        return moment if moment.tzinfo else moment.replace(tzinfo=UTC)

    @staticmethod
    def json(value: Any) -> str:
        return json.dumps(value)

    @staticmethod
    def read_json(value: Any) -> Any:
        """A JSON column's value (psycopg parses it already, sqlite3 gives the text)."""
        return json.loads(value) if isinstance(value, str | bytes) else value


#: The last datetime ``Driver.time`` wrote as SQLite text, and the text (the tuple holds the
#: datetime, so ``is`` can never mistake a new one at the same address for it).
_last_time: tuple[datetime | None, str] = (None, "")


def _remember_time(moment: datetime, text: str) -> None:
    global _last_time
    _last_time = (moment, text)  # one assignment: threads see the old pair or the new one


def sql_literal(*states: StrEnum) -> str:
    """States as SQL string literals (``'leased'``, several comma-separated), for statement text
    written once at import: a statement names a state by its enum, so renaming one cannot leave
    a query comparing with a value nothing holds any more."""
    return ", ".join("'" + state.value.replace("'", "''") + "'" for state in states)


def placeholders(names: Iterable[str]) -> str:
    """``:a, :b`` for an INSERT's VALUES list."""
    return ", ".join(f":{name}" for name in names)


class InsertRows:
    """An INSERT of many rows, each a tuple of ``columns`` in that order (``fixed`` columns are
    set to the same SQL literal in every row), as multi-row ``VALUES`` statements of up to
    ``batch`` rows, fewer executions than ``executemany`` of a one-row statement. One
    statement text per row count up to ``batch``,
    each made once: the drivers' statement caches keep them."""

    __slots__ = ("_row", "_statements", "batch", "head")

    def __init__(self, table: str, columns: Sequence[str], *, fixed: Mapping[str, str] | None = None,
                 batch: int = 32) -> None:  # fmt: skip
        fixed = fixed or {}
        self.head = f"INSERT INTO {table} ({', '.join([*columns, *fixed])}) VALUES "
        self._row = f"({', '.join(['?'] * len(columns) + list(fixed.values()))})"
        self.batch = batch
        self._statements: dict[int, Sql] = {}

    def statement(self, rows: int) -> Sql:
        """The positional statement of ``rows`` rows (1 to ``batch``)."""
        found = self._statements.get(rows)
        if found is None:
            if not 1 <= rows <= self.batch:
                raise ValueError(f"InsertRows: {rows} rows, expected 1 to {self.batch}")
            found = self._statements[rows] = Sql(self.head + ", ".join([self._row] * rows), positional=True)
        return found

