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
import os
import re
import select
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple, TypeVar, cast

try:
    import fcntl
except ImportError:  # not on Windows: processes wait in SQLite's busy handler there
    fcntl = None  # type: ignore[assignment]

from sqlalchemy import Connection, Engine, Table, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from server.driver import DRIVER, Driver, Sql
from server.errors import ApiError
from server.storage import Episode

T = TypeVar("T")

#: Execution option of the engine behind ``Database.read()`` sessions.
READ_ONLY = "legibility_read_only"
#: Execution option of the event loop's own SQLite connection: its BEGIN never waits.
NO_WAIT = "legibility_no_wait"

_BEGIN = Sql("BEGIN")
_BEGIN_IMMEDIATE = Sql("BEGIN IMMEDIATE")


class WriteLockElsewhere(Exception):
    """SQLite's write lock is held by another program (a shell, a backup): the event loop's
    connection does not wait for it; its units of work go to the SQLite thread, which does."""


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


#: SQLite's automatic checkpoint: the COMMIT that takes the write-ahead log past this many pages
#: copies the log into the database itself, holding the write lock. A safety net only: the
#: background worker checkpoints twice a second, and a study's creation after each part.
WAL_AUTOCHECKPOINT_PAGES = 20_000


def make_engine(url: str, *, lock_timeout_ms: int = 15_000, **kwargs: Any) -> Engine:
    """An engine for ``url``; for SQLite, creates the folder and sets the pragmas."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        # A lock wait never hangs a request: past the timeout the statement fails (answered 503).
        postgres = parsed.get_backend_name() == "postgresql"
        connect_args = {"options": f"-c lock_timeout={int(lock_timeout_ms)}"} if postgres else {}
        engine = create_engine(
            url, pool_pre_ping=True, pool_size=10, max_overflow=20, connect_args=connect_args, **kwargs
        )
        if postgres:

            @event.listens_for(engine, "connect")
            def _on_connect_postgres(dbapi_connection: Any, _record: Any) -> None:
                # psycopg prepares a statement run five times and keeps 100: the loop's statements
                # and every row count of the multi-row INSERTs (server.driver.InsertRows) are more
                dbapi_connection.prepared_max = 512

        return engine
    if parsed.database and parsed.database != ":memory:":
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    # the statement cache holds every row count of the multi-row INSERTs (server.driver.InsertRows)
    sqlite_args: dict[str, Any] = {"check_same_thread": False, "timeout": 30, "cached_statements": 512}
    engine = create_engine(url, connect_args=sqlite_args, **kwargs)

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
        cursor.execute(f"PRAGMA wal_autocheckpoint={WAL_AUTOCHECKPOINT_PAGES}")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        # A reader's deferred BEGIN reads a snapshot and never takes the write lock.
        options = connection.get_execution_options()
        # on the driver's connection (not SQLAlchemy's statement path: every unit of work begins),
        # its errors as SQLAlchemy's: "database is locked" is answered 503 busy
        try:
            Driver.of_connection(connection).run(_BEGIN if options.get(READ_ONLY) else _BEGIN_IMMEDIATE, {})
        except OperationalError as exc:
            if options.get(NO_WAIT) and "locked" in str(exc.orig):
                raise WriteLockElsewhere from exc
            raise

    return engine


class WriterLock:
    """SQLite's write lock as the processes of a server queue for it: a lock of this process,
    then an exclusive ``flock`` on a file beside the database that every server process of it
    takes. A process waiting for another's write is woken the moment it is released: SQLite's
    own busy handler sleeps 1, 2, 5 ... 100 ms between tries, which made the p99 of two
    workers a quarter of a second. (Others writing the file, the CLI or a migration, are
    still waited for by the busy handler.)"""

    def __init__(self, database: str | None) -> None:
        self._thread = threading.Lock()
        self._file: int | None = None
        if fcntl is not None and database and database != ":memory:":
            self._file = os.open(f"{database}-writer", os.O_RDWR | os.O_CREAT, 0o644)

    def acquire(self, *, blocking: bool = True) -> bool:
        """False (not blocking) if another thread of this process holds it; another process's
        hold is waited out either way, in the kernel."""
        if not self._thread.acquire(blocking=blocking):
            return False
        if self._file is not None:
            try:
                fcntl.flock(self._file, fcntl.LOCK_EX)
            except BaseException:
                self._thread.release()
                raise
        return True

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
        self._thread.release()

    def __enter__(self) -> WriterLock:
        self.acquire()
        return self

    def __exit__(self, *_: object) -> None:
        self.release()

    def close(self) -> None:
        if self._file is not None:
            os.close(self._file)
            self._file = None


class Database:
    """An engine and its session factory, with one transaction per unit of work."""

    def __init__(self, url: str, *, lock_timeout_ms: int = 15_000) -> None:
        self.url = url
        self.engine = make_engine(url, lock_timeout_ms=lock_timeout_ms)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._readers = sessionmaker(
            self.engine.execution_options(**{READ_ONLY: True}), expire_on_commit=False, autoflush=False
        )
        self._writer = WriterLock(self.engine.url.database) if is_sqlite(self.engine) else None
        self._executor = (
            ThreadPoolExecutor(1, thread_name_prefix="sqlite") if is_sqlite(self.engine) else None
        )
        self._loop_connection: Connection | None = None
        self._queued: list[_Unit] = []
        #: Failing writes (a full disk, an unreachable server): the app's error handlers log
        #: the start of an episode (``server.app``), the next committed transaction its end.
        self.trouble = Episode("requests", meanwhile="answering 503 storage_unavailable with Retry-After")

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on error."""
        if self._writer is not None:
            self._writer.acquire()
        try:
            with self.sessions.begin() as session:
                yield session
            self.trouble.worked()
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

    async def run(self, work: Callable[[Session], T], *, committed: Callable[[T], None] | None = None) -> T:
        """Run ``work(session)`` in a transaction, committed before this returns its result.
        ``committed(result)`` is called once that transaction is committed, even if the
        caller is gone by then (a request cancelled meanwhile): what counts stored rows.

        The participant loop's path (the routes' ``await db.run(work)``). Units of work
        queued in the same turn of the event loop, or in the next few while more keep coming
        (``GATHERING_TURNS``), commit together (group commit): one refused
        is undone alone and the others are stored (``_commit_group``); every caller hears
        back only once the commit is done, so nothing is acknowledged
        before it is stored. A unit takes well under a millisecond of Python, so the group
        runs right here on the event loop, on the loop's own connection: handing it to a
        thread and back cost more than the work, most of it in threads contending for the
        interpreter lock.

        SQLite: while another thread of this process holds the write lock (the background
        worker resolving an expired snippet), or another program does (a shell, a backup: the loop's
        connection never waits in SQLite's busy handler), the group goes to the one SQLite
        thread instead and the loop goes on serving; another server process's hold is
        waited out on ``WriterLock``'s file lock, woken at its release. PostgreSQL: each worker process commits one group at a time (several
        workers are the concurrency); a row lock waits at most ``lock_timeout`` (503 busy).
        """
        loop = asyncio.get_running_loop()
        unit = _Unit(work, loop.create_future(), committed)
        self._queued.append(unit)
        if len(self._queued) == 1:
            loop.call_soon(partial(self._commit_queued, loop, seen=1, turns=0))
        return cast(T, await unit.outcome)

    #: Turns of the event loop a group goes on gathering units while each turn brings more.
    #: Under a burst, requests read in the next turns join it, and the commit's fixed cost is
    #: shared by about twice as many (benchmarks/README.md, session 14); a turn that brings none
    #: commits at once, so a request alone waits no longer than before.
    GATHERING_TURNS = 3

    def _commit_queued(self, loop: asyncio.AbstractEventLoop, *, seen: int, turns: int) -> None:
        if len(self._queued) > seen and turns < self.GATHERING_TURNS:  # still arriving
            loop.call_soon(partial(self._commit_queued, loop, seen=len(self._queued), turns=turns + 1))
            return
        units, self._queued = self._queued, []
        try:
            if self._writer is not None and not self._writer.acquire(blocking=False):
                assert self._executor is not None
                self._executor.submit(self._commit_elsewhere, units, loop)
                return
            try:
                outcomes = _commit_group(units, self._connection_of_the_loop())
            finally:
                if self._writer is not None:
                    self._writer.release()
        except BaseException as exc:  # nothing of the group is stored: every caller hears why
            outcomes = [_Failed(exc)] * len(units)
        if len(outcomes) < len(units) or any(
            isinstance(o, _Failed) and not isinstance(o.error, ApiError) for o in outcomes
        ):
            self._discard_the_loop_connection()  # whatever failed, the next group starts afresh
        if len(outcomes) < len(units):  # another program holds the write lock: wait off the loop
            assert self._executor is not None
            self._executor.submit(self._commit_elsewhere, units[len(outcomes) :], loop)
        self._settle(units[: len(outcomes)], outcomes)

    def _commit_elsewhere(self, units: list[_Unit], loop: asyncio.AbstractEventLoop) -> None:
        """The SQLite thread's turn: the group, once the write lock is this thread's."""
        try:
            with self.engine.connect() as connection:
                assert self._writer is not None
                with self._writer:
                    outcomes = _commit_group(units, connection)
        except BaseException as exc:
            outcomes = [_Failed(exc)] * len(units)
        loop.call_soon_threadsafe(self._settle, units, outcomes)

    def _settle(self, units: list[_Unit], outcomes: list[Any]) -> None:
        """Tell each caller (on the event loop, after the commit)."""
        stored = False
        for unit, outcome in zip(units, outcomes, strict=True):
            if isinstance(outcome, _Failed):
                if not unit.outcome.done():  # else its request was cancelled meanwhile
                    unit.outcome.set_exception(outcome.error)
                continue
            stored = True
            if unit.committed is not None:
                unit.committed(outcome)
            if not unit.outcome.done():
                unit.outcome.set_result(outcome)
        if stored:
            self.trouble.worked()

    def _connection_of_the_loop(self) -> Connection:
        if self._loop_connection is not None and self._writer is None and _dropped(self._loop_connection):
            self._discard_the_loop_connection()
        if self._loop_connection is None:
            self._loop_connection = self.engine.connect()
            if self._writer is not None:  # SQLite: never sleep in the busy handler on the loop
                self._loop_connection = self._loop_connection.execution_options(**{NO_WAIT: True})
                driver = self._loop_connection.connection.driver_connection
                assert driver is not None
                driver.execute("PRAGMA busy_timeout=0")
                # A statement's journal (the pages a multi-row INSERT changes, kept to undo it)
                # goes past SQLite's 64 KiB in memory to a temp file: ~40 write calls an answer
                # pair when each unit had a savepoint (benchmarks/README.md, session 10). In
                # memory: a group's units are small, and this connection runs no export's sort.
                driver.execute("PRAGMA temp_store=MEMORY")
        return self._loop_connection

    def _discard_the_loop_connection(self) -> None:
        """After a failed transaction: closed (not back to the pool: on SQLite its busy
        timeout is the loop's), and a fresh connection for the next group."""
        connection, self._loop_connection = self._loop_connection, None
        if connection is not None:
            with suppress(Exception):
                connection.invalidate()
                connection.close()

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
        if self._writer is not None:
            self._writer.close()


def _dropped(connection: Connection) -> bool:
    """Whether PostgreSQL dropped this idle connection (a restart, a failover, an idle timeout,
    ``pg_terminate_backend``): it is closed, or its socket has something to read while no
    statement is running, which is the server's goodbye. Checked before each group, at the
    cost of one non-blocking ``select`` instead of a round trip."""
    driver = connection.connection.driver_connection
    if driver is None or getattr(driver, "closed", False):
        return True
    try:
        readable, _, _ = select.select([driver.fileno()], [], [], 0)
    except (OSError, ValueError):
        return True
    return bool(readable)


class _Unit(NamedTuple):  # a tuple, not a frozen dataclass: made for every request
    """A queued unit of work and the future its caller awaits."""

    work: Callable[[Session], Any]
    outcome: asyncio.Future[Any]
    committed: Callable[[Any], None] | None


@dataclass(frozen=True)
class _Failed:
    error: BaseException


class _Regroup(Exception):
    """A unit of a group failed in a way that may have undone the group's transaction: the
    group was rolled back, and its units run again one at a time."""


def _commit_group(units: list[_Unit], connection: Connection) -> list[Any]:
    """Every unit's result, or ``_Failed`` with what it raised (a refused unit writes nothing).

    The units commit together, and a refusal (an ``ApiError``) is undone alone, the others
    stored. On PostgreSQL each unit runs in a savepoint, rolled back to on a refusal. On
    SQLite a savepoint copies every page a unit changes into a journal, in case it is rolled
    back (5 % of an answer's instructions, benchmarks/README.md, session 13), while the
    participant loop refuses before it writes: there a unit runs without one, and a unit
    refused after it changed a row (the connection's ``total_changes`` moved) is handled as
    any other error is. Any other error may have undone the transaction (the ORM rolls back
    after a failed flush), so the group is rolled back and every unit runs again alone.
    Raises when a transaction itself fails: then nothing of the group is acknowledged.

    Fewer outcomes than units: the event loop's connection found SQLite's write lock held by
    another program (``WriteLockElsewhere``), and the units past them did not run.
    """
    if len(units) > 1:
        try:
            return _commit_together(units, connection)
        except _Regroup:
            pass
        except WriteLockElsewhere:
            return []
    outcomes = []
    for unit in units:
        try:
            outcomes.append(_commit_alone(unit.work, connection))
        except WriteLockElsewhere:
            break
    return outcomes


def _commit_together(units: list[_Unit], connection: Connection) -> list[Any]:
    outcomes: list[Any] = []
    session: Session | None = None
    try:
        with connection.begin() as transaction:
            driver = connection.connection.driver_connection
            assert driver is not None
            # savepoints on the driver, not SQLAlchemy's: one per unit of work (PostgreSQL)
            savepoints = connection.dialect.name != "sqlite"
            for unit in units:
                if savepoints:
                    driver.execute("SAVEPOINT unit")
                changes = None if savepoints else driver.total_changes
                # A unit on the driver alone leaves its session untouched, and the next unit
                # gets it too: no session made and closed per unit.
                if session is None:
                    session = _joining_session(connection)
                try:
                    outcomes.append(unit.work(session))
                    session.flush()
                except ApiError as exc:
                    outcomes.append(_Failed(exc))
                except Exception as exc:
                    raise _Regroup from exc
                finally:
                    if _used(session):
                        session.close()
                        session = None
                if not transaction.is_active:
                    raise _Regroup
                refused = isinstance(outcomes[-1], _Failed)
                if savepoints:
                    if refused:
                        driver.execute("ROLLBACK TO unit")
                    driver.execute("RELEASE unit")
                elif refused and driver.total_changes != changes:  # SQLite: refused after it wrote
                    raise _Regroup
    finally:
        if session is not None:
            session.close()
    return outcomes


def _commit_alone(work: Callable[[Session], Any], connection: Connection) -> Any:
    """One unit in its own transaction: its result (committed), or ``_Failed`` (nothing stored)."""
    try:
        with connection.begin():
            session = _joining_session(connection)
            try:
                result = work(session)
                session.flush()
            finally:
                session.close()
    except WriteLockElsewhere:
        raise  # nothing ran: the unit goes to the SQLite thread
    except Exception as exc:
        return _Failed(exc)
    return result


def _used(session: Session) -> bool:
    """Whether a unit of work used the session's ORM side (began its transaction, or holds
    an object): only an untouched session may be handed to the next unit."""
    return (
        session.in_transaction() or bool(session.identity_map) or bool(session.new) or bool(session.deleted)
    )


def _joining_session(connection: Connection) -> Session:
    """A session in the connection's transaction: it flushes into it, never commits it; it
    carries the connection's driver (``Driver.of``)."""
    return Session(
        bind=connection, expire_on_commit=False, join_transaction_mode="rollback_only",
        info={DRIVER: Driver.of_connection(connection)},
    )  # fmt: skip


def shown_url(url: str) -> str:
    """``url`` as it may be printed, logged or put in an error: its password as ``***``."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:  # not a URL SQLAlchemy reads; still hide what looks like user:password@
        return re.sub(r"(://[^:/@]*:)[^@]*@", r"\1***@", url)


def hide_password(text: str, url: str) -> str:
    """``text`` (e.g. a driver's error message) with the password of ``url`` in it as ``***``."""
    try:
        password = make_url(url).password
    except ArgumentError:
        return text.replace(url, shown_url(url))
    return text.replace(str(password), "***") if password else text


class MissingDatabase(ValueError):
    """The URL names no database: a SQLite file that does not exist (nothing is created)."""


def require_database(url: str) -> None:
    """Refuse a URL that is not one, or a SQLite file that does not exist, before
    anything opens it (opening a SQLite URL creates the file)."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise MissingDatabase(
            f"{shown_url(url)!r} is not a database URL (e.g. sqlite:///data/legibility.sqlite)"
        ) from None
    sqlite_file = parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:")
    if sqlite_file and not Path(str(parsed.database)).is_file():
        raise MissingDatabase(f"no database at {parsed.database} (from {shown_url(url)})")
