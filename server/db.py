"""Engine and sessions: SQLite (WAL, IMMEDIATE transactions) or PostgreSQL.

Every write transaction on SQLite starts with ``BEGIN IMMEDIATE``, so two
processes (several uvicorn workers) never interleave a read-modify-write;
on PostgreSQL the learning loop takes row locks (``SELECT ... FOR UPDATE``).
Within one process a lock additionally queues SQLite writers, so that they
wait on each other in order instead of in SQLite's sleeping busy handler;
correctness never depends on it.

Read-only work (exports, the dashboard's polling, analysis) uses
``Database.read()``: on SQLite a deferred ``BEGIN`` that reads one WAL
snapshot and takes neither lock, on PostgreSQL a ``READ ONLY`` transaction;
it is always rolled back, so it can never write. A long read therefore never
holds up a participant's answer.

A transaction begins and ends inside one function call (``db.run(work)``
in the route), never across a FastAPI dependency with ``yield``: those run
their enter and exit code in separate worker threads, and a transaction that
needs a second thread to commit can deadlock a busy thread pool.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar, cast

from sqlalchemy import Connection, Engine, Table, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError
from sqlalchemy.orm import Session, sessionmaker

T = TypeVar("T")

#: Execution option of the engine behind ``Database.read()`` sessions.
READ_ONLY = "legibility_read_only"


def table_of(model: type[Any]) -> Table:
    """A mapped class's table, for Core statements (the hot paths skip the ORM's unit of work)."""
    return cast(Table, model.__table__)


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def advisory_lock(session: Session, key: str) -> None:
    """Serialise the transactions that take the same ``key`` until they end (PostgreSQL).

    On SQLite every write transaction holds the database lock already (BEGIN IMMEDIATE).
    Callers that take several keys take them in one fixed order, so none deadlocks.
    """
    bind = session.get_bind()
    if bind.dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(hashtextextended(:key, 0))"), {"key": key})


def make_engine(url: str, *, lock_timeout_ms: int = 15_000, **kwargs: Any) -> Engine:
    """An engine for ``url``; for SQLite, creates the folder and sets the pragmas."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        # A lock wait never hangs a request: past the timeout the statement fails (answered 503).
        postgres = parsed.get_backend_name() == "postgresql"
        connect_args = {"options": f"-c lock_timeout={int(lock_timeout_ms)}"} if postgres else {}
        return create_engine(
            url, pool_pre_ping=True, pool_size=10, max_overflow=20, connect_args=connect_args, **kwargs
        )
    if parsed.database and parsed.database != ":memory:":
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # we issue BEGIN ourselves, below
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.execute("PRAGMA foreign_keys=ON")
        # Checkpoints (with their fsync) happen in the background worker, not in a
        # request; the high automatic threshold is only a safety net.
        cursor.execute("PRAGMA wal_autocheckpoint=20000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        # A reader's deferred BEGIN reads a snapshot and never takes the write lock.
        reader = connection.get_execution_options().get(READ_ONLY, False)
        # on the driver's connection: SQLAlchemy's statement path costs more than the BEGIN
        connection.connection.driver_connection.execute("BEGIN" if reader else "BEGIN IMMEDIATE")

    return engine


class Database:
    """An engine and its session factory, with one transaction per unit of work."""

    def __init__(self, url: str, *, lock_timeout_ms: int = 15_000) -> None:
        self.url = url
        self.engine = make_engine(url, lock_timeout_ms=lock_timeout_ms)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._readers = sessionmaker(
            self.engine.execution_options(**{READ_ONLY: True}), expire_on_commit=False, autoflush=False
        )
        self._writer = threading.Lock() if is_sqlite(self.engine) else None
        self._executor = (
            ThreadPoolExecutor(1, thread_name_prefix="sqlite") if is_sqlite(self.engine) else None
        )
        self._loop_connection: Connection | None = None

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on error."""
        if self._writer is not None:
            self._writer.acquire()
        try:
            with self.sessions.begin() as session:
                yield session
        finally:
            if self._writer is not None:
                self._writer.release()

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A session for reading only: no write lock, never committed (module docstring)."""
        with self._readers() as session:
            if not is_sqlite(self.engine):
                session.execute(text("SET TRANSACTION READ ONLY"))
            try:
                yield session
            finally:
                session.rollback()

    async def run(self, work: Callable[[Session], T]) -> T:
        """Run ``work(session)`` in one transaction and return its result.

        A participant's unit of work takes well under a millisecond of Python, so it runs
        right here on the event loop, on the loop's own connection: handing it to a
        thread and back cost more than the work, most of it in threads contending for
        the interpreter lock. SQLite: when this process's write lock is free; while
        another thread of this process holds it (the background worker storing a chunk)
        the work queues on the one SQLite thread instead, in arrival order, and the loop
        goes on serving. PostgreSQL: always, each worker process one transaction at a
        time (several workers are the concurrency); a row lock is waited for at most
        ``lock_timeout`` (then 503 busy). Another process's SQLite write lock is waited
        for by SQLite's busy handler either way.
        """
        if self._writer is None:
            with self._loop_transaction() as session:
                return work(session)
        if self._writer.acquire(blocking=False):
            try:
                with self._loop_transaction() as session:
                    return work(session)
            finally:
                self._writer.release()
        assert self._executor is not None
        return await asyncio.get_running_loop().run_in_executor(self._executor, self._run, work)

    @contextmanager
    def _loop_transaction(self) -> Iterator[Session]:
        """One transaction on the event loop's own connection (SQLite: write lock held): a
        session per unit of work that joins the connection's transaction (it flushes into it
        and never commits it; the connection commits), without a pool checkout per request."""
        if self._loop_connection is None:
            self._loop_connection = self.engine.connect()
        connection = self._loop_connection
        try:
            with connection.begin():
                session = Session(bind=connection, expire_on_commit=False, join_transaction_mode="rollback_only")
                try:
                    yield session
                    session.flush()
                finally:
                    session.close()
        except BaseException:
            if connection.invalidated or connection.closed:  # a broken connection: a new one next time
                self._loop_connection = None
            raise

    def _run(self, work: Callable[[Session], T]) -> T:
        with self.transaction() as session:
            return work(session)

    def checkpoint(self) -> None:
        """Copy the SQLite write-ahead log into the database without blocking anyone."""
        if is_sqlite(self.engine):
            # On the driver connection itself: a checkpoint cannot run inside the
            # BEGIN IMMEDIATE that SQLAlchemy would open first.
            with self.engine.connect() as connection:
                driver = connection.connection.driver_connection
                assert driver is not None  # an open pooled connection always has one
                driver.execute("PRAGMA wal_checkpoint(PASSIVE)")

    def dispose(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        if self._loop_connection is not None:
            self._loop_connection.close()
            self._loop_connection = None
        self.engine.dispose()


class MissingDatabase(ValueError):
    """The URL names no database: a SQLite file that does not exist (nothing is created)."""


def require_database(url: str) -> None:
    """Refuse a URL that is not one, or a SQLite file that does not exist, before
    anything opens it (opening a SQLite URL creates the file)."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise MissingDatabase(
            f"{url!r} is not a database URL (e.g. sqlite:///data/legibility.sqlite)"
        ) from None
    sqlite_file = parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:")
    if sqlite_file and not Path(str(parsed.database)).is_file():
        raise MissingDatabase(f"no database at {parsed.database} (from {url})")
