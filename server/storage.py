"""When the database cannot take a write: which errors mean "retry later", and one log line
per episode of failure instead of a traceback per request.

``database_trouble`` sorts a database error into ``busy`` (a lock not granted in time: the
answer is 503 busy) or ``storage`` (a full disk, an I/O error, a database server that does
not answer: 503 storage_unavailable), or None (a bug: a 500, with its traceback). Both the
app's exception handlers (``server.app``, which the participant loop's refusals go through)
and the background worker ask it, so the family is decided in this one place.

Nothing partial is stored meanwhile: every unit of work is one transaction, rolled back when
its statement or its COMMIT fails; when space returns the next transaction simply succeeds.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from typing import Literal, NamedTuple

from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeout

try:
    import psycopg
except ImportError:  # PostgreSQL is an optional extra
    psycopg = None  # type: ignore[assignment]

log = logging.getLogger("legibility.storage")

TroubleKind = Literal["busy", "storage"]


class Trouble(NamedTuple):
    kind: TroubleKind
    reason: str


# SQLite's primary result codes (an extended code's low byte: SQLITE_IOERR_WRITE is IOERR)
_SQLITE_BUSY = {5: "the database is locked", 6: "a database table is locked"}
_SQLITE_STORAGE = {
    8: "the database cannot be written (read-only)",
    10: "disk I/O error",  # e.g. EFBIG past the file size limit, EIO
    13: "database or disk is full",
    14: "the database file cannot be opened",
}
#: PostgreSQL SQLSTATEs of a lock not granted in time: lock_not_available (lock_timeout),
#: deadlock_detected, serialization_failure, query_canceled (a statement timeout).
_POSTGRES_BUSY = {"55P03", "40P01", "40001", "57014"}
#: PostgreSQL SQLSTATEs of a server that cannot take the work now: admin/crash shutdown, and
#: cannot_connect_now (starting up); classes 08 (connection) and 53 (disk full, out of
#: memory, too many connections) are matched by their first two characters.
_POSTGRES_STORAGE = {"57P01", "57P02", "57P03"}


def database_trouble(exc: BaseException) -> Trouble | None:
    """What kind of transient database failure ``exc`` is (None: not one; a bug)."""
    if isinstance(exc, PoolTimeout):  # every pooled connection in use past the pool's timeout
        return Trouble("busy", "no database connection was free in time")
    orig = exc.orig if isinstance(exc, DBAPIError) else exc
    if isinstance(orig, sqlite3.Error):
        code = getattr(orig, "sqlite_errorcode", None)
        primary = code & 0xFF if isinstance(code, int) else None
        if primary in _SQLITE_BUSY:
            return Trouble("busy", _SQLITE_BUSY[primary])
        if primary in _SQLITE_STORAGE:
            return Trouble("storage", f"SQLite: {_SQLITE_STORAGE[primary]}")
    elif psycopg is not None and isinstance(orig, psycopg.Error):
        state = orig.sqlstate or ""
        if state in _POSTGRES_BUSY:
            return Trouble("busy", f"PostgreSQL {state}: {first_line(orig)}")
        if state in _POSTGRES_STORAGE or state[:2] in ("08", "53"):
            return Trouble("storage", f"PostgreSQL {state}: {first_line(orig)}")
        if not state and isinstance(orig, psycopg.OperationalError):  # no server said anything
            return Trouble("storage", f"PostgreSQL unreachable: {first_line(orig)}")
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return Trouble("storage", f"the database connection was lost: {first_line(orig)}")
    if isinstance(exc, DBAPIError | sqlite3.Error):
        # another driver, or an error without SQLite's code: by its message
        text = str(orig).lower()
        if "disk is full" in text or "disk i/o error" in text:
            return Trouble("storage", first_line(orig))
        if "lock" in text or "busy" in text:  # what the app always answered 503 busy
            return Trouble("busy", first_line(orig))
    return None


def first_line(exc: BaseException | None) -> str:
    """An error's message, its first line (a driver's may add the statement or a hint)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class Episode:
    """One log line when ``who`` starts failing, one when it works again, nothing between:
    a full disk must not write a traceback per request (onto the same full disk, often).

    A nearly full disk flaps (a small write still fits where a larger one failed): the
    episode ends only at a success ``QUIET_SECONDS`` after the last failure, so that a
    flapping disk is one episode, not a pair of lines per flap.

    ``failed`` and ``worked`` are called from the event loop and from threads; the check of
    the common case (nothing failing) is one attribute read, without a lock."""

    QUIET_SECONDS = 2.0

    def __init__(self, who: str, *, meanwhile: str) -> None:
        self.who = who
        self.meanwhile = meanwhile
        self._since: float | None = None
        self._last_failure = 0.0
        self._failures = 0
        self._lock = threading.Lock()

    @property
    def failing(self) -> bool:
        return self._since is not None

    def failed(self, trouble: Trouble) -> None:
        with self._lock:
            self._failures += 1
            self._last_failure = time.monotonic()
            if self._since is not None:
                return
            self._since = self._last_failure
        log.error("%s: %s; %s (logged once, until it works again)", self.who, trouble.reason, self.meanwhile)

    def worked(self) -> None:
        if self._since is None:
            return
        with self._lock:
            now = time.monotonic()
            if self._since is None or now - self._last_failure < self.QUIET_SECONDS:
                return
            seconds, failures = self._last_failure - self._since, self._failures
            self._since, self._failures = None, 0
        log.warning("%s: the database works again; it failed %d times over %.1f s", self.who, failures, seconds)
