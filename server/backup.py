"""Backups of a study database while the server serves it, and their restore
(``legibility backup`` and ``legibility restore``; docs/backups.md).

SQLite: SQLite's online backup API, page by page, inside one read transaction of the
source, so the copy is the database as it was when the backup began (every answer
acknowledged before then is in it); the copy is made a standalone file (no ``-wal`` beside
it) and checked with ``PRAGMA integrity_check``. PostgreSQL: ``pg_dump --format=custom``
on a snapshot exported by a transaction of ours, in which the summary's counts are read.

Either way the copy is written beside the final file under a temporary name and renamed
over it only once complete, so a failed backup never leaves a half file under that name.
A database URL is only ever shown without its password (``display_url``).
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError
from sqlalchemy.pool import NullPool

#: The first bytes of a SQLite database file and of a ``pg_dump --format=custom`` archive.
SQLITE_MAGIC = b"SQLite format 3\x00"
PG_DUMP_MAGIC = b"PGDMP"
#: Pages copied per step of SQLite's backup API (4 MiB of 4 KiB pages).
PAGES_PER_STEP = 1024

#: What each backend's backups are.
_KINDS = {"sqlite": "a SQLite backup", "postgresql": "a PostgreSQL dump (pg_dump --format=custom)"}

_COUNTS = "SELECT (SELECT count(*) FROM participants), (SELECT count(*) FROM responses)"


class BackupError(Exception):
    """A backup or restore that cannot be done: one line for the operator."""


def display_url(url: str) -> str:
    """The URL as it may be printed: never with its password."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "(not a database URL)"


def backup(*, url: str, out: Path, pages_per_step: int = PAGES_PER_STEP) -> dict[str, Any]:
    """Copy the database at ``url`` to ``out`` while it is in use; the summary of the copy."""
    parsed = _parse(url)
    start = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.parent / f".{out.name}.{os.getpid()}.partial"
    try:
        # participants' data (their platform ids too): for the owner's eyes only, from the start
        os.close(os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600))
        if parsed.get_backend_name() == "sqlite":
            source = _sqlite_file(parsed, url=url)
            if out.resolve() == source.resolve():
                raise BackupError(f"--out: {out} is the database itself; write the backup elsewhere")
            participants, responses = _backup_sqlite(
                source=source, partial=partial, pages_per_step=pages_per_step
            )
        elif parsed.get_backend_name() == "postgresql":
            participants, responses = _backup_postgres(parsed, url=url, partial=partial)
        else:
            raise BackupError(
                f"--db: cannot back up a {parsed.get_backend_name()} database (SQLite or PostgreSQL)"
            )
        _fsync(partial)
        os.replace(partial, out)  # atomic: the final name holds the old file or the whole new one
        with suppress(OSError):  # not every system can fsync a directory (Windows)
            _fsync(out.parent)
    finally:
        with suppress(FileNotFoundError):
            partial.unlink()
    return {
        "database": display_url(url), "file": str(out), "bytes": out.stat().st_size,
        "seconds": round(time.perf_counter() - start, 3), "participants": participants, "responses": responses,
    }  # fmt: skip


def restore(*, url: str, source: Path, force: bool = False) -> dict[str, Any]:
    """Put the backup ``source`` into the database at ``url`` and migrate it to head; refuses a
    database with anything in it unless ``force``. The summary of the restored database."""
    parsed = _parse(url)
    start = time.perf_counter()
    if not source.is_file():
        raise BackupError(f"--from: no file at {source}")
    kind = _kind_of_file(source)
    backend = parsed.get_backend_name()
    if backend not in _KINDS:
        raise BackupError(f"--db: cannot restore into a {backend} database (SQLite or PostgreSQL)")
    if kind != backend:
        raise BackupError(_wrong_kind(source, kind=kind, wanted=backend))
    if backend == "sqlite":
        _restore_sqlite(source=source, target=_sqlite_path(parsed), url=url, force=force)
    else:
        _restore_postgres(source=source, url=url, force=force)
    from server.migrate import upgrade  # alembic: only once there is something to migrate

    try:
        upgrade(url)  # a backup of an older version: its schema, brought to this version's
    except Exception as exc:
        raise BackupError(f"restored, but migrating {display_url(url)} failed: {_first_line(exc)}") from None
    with _connection(url) as connection:
        participants, responses = connection.execute(text(_COUNTS)).one()
        revision = connection.execute(text("SELECT version_num FROM alembic_version")).scalar_one()
    return {
        "database": display_url(url), "from": str(source), "seconds": round(time.perf_counter() - start, 3),
        "participants": participants, "responses": responses, "revision": revision,
    }  # fmt: skip


def find_pg_tool(name: str) -> str:
    """The newest ``pg_dump``, ``pg_restore`` or ``psql`` on PATH or under /usr/lib/postgresql/*/bin: a
    dump needs a pg_dump at least as new as the server, and Debian installs each major
    version beside the others (its /usr/bin one picks a version by rules of its own)."""
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    on_path = shutil.which(name)
    if on_path:
        candidates.append(on_path)
    versions = [(version, tool) for tool in candidates if (version := _tool_version(tool)) is not None]
    if not versions:
        raise BackupError(
            f"{name} not found (on PATH or under /usr/lib/postgresql/*/bin): install the PostgreSQL "
            f"client tools, e.g. `apt-get install postgresql-client`, of the server's major version or newer"
        )
    return max(versions)[1]


# ------------------------------------------------------------------------------------ SQLite


def _backup_sqlite(*, source: Path, partial: Path, pages_per_step: int) -> tuple[int, int]:
    """The copy in ``partial``, made standalone and checked; its participants and responses."""
    reader = sqlite3.connect(source, isolation_level=None, timeout=30)
    try:
        # One read transaction across every step: without it a write of the server between two
        # steps restarts the copy from its first page, which under steady answering may never
        # end (40 MB written every millisecond: not done in 30 s; with it, 0.4 s). In WAL mode
        # (the server's) a reader blocks no writer, so the server answers on throughout; the
        # steps only keep each call into SQLite short.
        reader.execute("BEGIN")
        tables = {row[0] for row in reader.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"participants", "responses"} <= tables:
            raise BackupError(f"--db: {source} is not a study database (no participants or responses table)")
        copy = sqlite3.connect(partial, isolation_level=None)
        try:
            reader.backup(copy, pages=pages_per_step)
            reader.execute("ROLLBACK")
            # the pages say WAL mode, as the source's do: a copy in rollback-journal mode is one file
            copy.execute("PRAGMA journal_mode=DELETE")
            problems = [row[0] for row in copy.execute("PRAGMA integrity_check")]
            if problems != ["ok"]:
                raise BackupError(f"the copy failed PRAGMA integrity_check: {'; '.join(problems[:3])}")
            participants, responses = copy.execute(_COUNTS).fetchone()
        finally:
            copy.close()
    except sqlite3.Error as exc:
        raise BackupError(f"--db: cannot back up {source}: {exc}") from None
    finally:
        reader.close()
    return int(participants), int(responses)


def _restore_sqlite(*, source: Path, target: Path, url: str, force: bool) -> None:
    try:
        backup_file = sqlite3.connect(f"{source.resolve().as_uri()}?mode=ro", uri=True)
        try:
            problems = [row[0] for row in backup_file.execute("PRAGMA integrity_check")]
            if problems != ["ok"]:
                raise BackupError(
                    f"--from: {source} failed PRAGMA integrity_check: {'; '.join(problems[:3])}"
                )
            if not _sqlite_tables(backup_file) >= {"alembic_version", "participants"}:
                raise BackupError(f"--from: {source} is a SQLite file but not a backup of a study database")
            held = _sqlite_contents(target)
            if held and not force:
                raise BackupError(
                    f"--db: {display_url(url)} {held}; to replace it with the backup, add --force"
                )
            target.parent.mkdir(parents=True, exist_ok=True)
            # Through the target's own connection, page by page: its -wal (if any) stays
            # consistent with it, which copying the file over it would not keep.
            restored = sqlite3.connect(target, isolation_level=None, timeout=30)
            try:
                backup_file.backup(restored)
            finally:
                restored.close()
        finally:
            backup_file.close()
    except sqlite3.Error as exc:
        raise BackupError(f"cannot restore {source} into {target}: {exc}") from None


def _sqlite_contents(path: Path) -> str | None:
    """What a SQLite file holds that a restore would destroy (None: nothing)."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        tables = _sqlite_tables(connection)
        if not tables:
            return None
        if "alembic_version" not in tables:
            return "holds tables of something other than a study database"
        studies, participants = (
            connection.execute(f"SELECT count(*) FROM {table}").fetchone()[0] if table in tables else 0
            for table in ("studies", "participants")
        )
    finally:
        connection.close()
    if studies or participants:
        return f"is not empty ({studies} studies, {participants} participants)"
    return None


def _sqlite_tables(connection: sqlite3.Connection) -> set[str]:
    return {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _sqlite_path(parsed: URL) -> Path:
    if parsed.database in (None, "", ":memory:"):
        raise BackupError("--db: an in-memory SQLite database has nothing to back up or restore into")
    return Path(str(parsed.database))


def _sqlite_file(parsed: URL, *, url: str) -> Path:
    path = _sqlite_path(parsed)
    if not path.is_file():  # sqlite3.connect would create it
        raise BackupError(f"--db: no database at {path} (from {display_url(url)})")
    return path


# -------------------------------------------------------------------------------- PostgreSQL


def _backup_postgres(parsed: URL, *, url: str, partial: Path) -> tuple[int, int]:
    """pg_dump into ``partial`` on a snapshot of ours; the participants and responses in it."""
    pg_dump = find_pg_tool("pg_dump")
    with _connection(url) as connection:
        try:
            # REPEATABLE READ: every statement of the transaction, and pg_dump's on the exported
            # snapshot, see the database as it was at the first one
            connection.execute(text("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY"))
            snapshot = connection.execute(text("SELECT pg_export_snapshot()")).scalar_one()
            if connection.execute(text("SELECT to_regclass('participants') IS NULL")).scalar_one():
                raise BackupError(f"--db: {display_url(url)} is not a study database (no participants table)")
            participants, responses = connection.execute(text(_COUNTS)).one()
        except SQLAlchemyError as exc:
            raise BackupError(f"--db: cannot back up {display_url(url)}: {_first_line(exc)}") from None
        # the snapshot lives as long as the transaction exporting it: pg_dump runs inside it
        _run_pg_tool(pg_dump, parsed, "--format=custom", f"--snapshot={snapshot}", f"--file={partial}")
    return int(participants), int(responses)


def _restore_postgres(*, source: Path, url: str, force: bool) -> None:
    pg_restore = find_pg_tool("pg_restore")
    listing = subprocess.run([pg_restore, "--list", str(source)], capture_output=True, text=True)
    if listing.returncode != 0:
        raise BackupError(f"--from: {source} is not a readable dump: {listing.stderr.strip()}")
    if not re.search(r"\bTABLE \S+ alembic_version\b", listing.stdout):
        raise BackupError(f"--from: {source} is a PostgreSQL dump but not of a study database")
    with _connection(url) as connection:
        try:
            tables = connection.execute(text(
                "SELECT quote_ident(schemaname) || '.' || quote_ident(tablename) FROM pg_catalog.pg_tables "
                "WHERE schemaname NOT IN ('pg_catalog', 'information_schema')"
            )).scalars().all()  # fmt: skip
        except SQLAlchemyError as exc:
            raise BackupError(f"--db: cannot read {display_url(url)}: {_first_line(exc)}") from None
    if tables and not force:
        raise BackupError(
            f"--db: {display_url(url)} is not empty ({len(tables)} tables); to replace them with the backup, add --force"
        )
    # The dump as SQL, after dropping every table the database has now (pg_restore --clean drops
    # only the dump's own tables, and a newer database's extra tables still reference them), all
    # in one psql transaction: a restore that fails half-way leaves the database as it was.
    script = subprocess.run([pg_restore, "--no-owner", "--file=-", str(source)], capture_output=True)
    if script.returncode != 0:
        raise BackupError(f"--from: pg_restore cannot read {source}: {script.stderr.decode(errors='replace').strip()}")
    drops = "".join(f"DROP TABLE IF EXISTS {table} CASCADE;\n" for table in tables).encode()
    _run_pg_tool(find_pg_tool("psql"), make_url(url), "--quiet", "--single-transaction", "--set=ON_ERROR_STOP=1",
                 "--file=-", stdin=drops + script.stdout)  # fmt: skip


def _run_pg_tool(tool: str, parsed: URL, *args: str, stdin: bytes | None = None) -> None:
    """Run pg_dump or pg_restore on the database of ``parsed``: its password in the environment
    (PGPASSWORD), never on a command line, where every user of the machine can read it."""
    env = dict(os.environ)
    if parsed.password is not None:
        env["PGPASSWORD"] = str(parsed.password)
    # libpq's own URI: the same host, port, user, database and query (sslmode ...), no password
    dbname = parsed.set(drivername="postgresql", password=None).render_as_string(hide_password=False)
    done = subprocess.run([tool, f"--dbname={dbname}", *args], env=env, capture_output=True, input=stdin)
    if done.returncode != 0:
        errors = done.stderr.decode(errors="replace").strip().splitlines()
        message = " ".join(errors[-3:]) or f"exit status {done.returncode}"
        raise BackupError(
            f"{Path(tool).name} failed on {parsed.render_as_string(hide_password=True)}: {message}"
        )


def _tool_version(tool: str) -> tuple[int, ...] | None:
    try:
        done = subprocess.run([tool, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    found = re.search(r"\) (\d+)(?:\.(\d+))?", done.stdout)  # "pg_dump (PostgreSQL) 15.18 (Debian ...)"
    if done.returncode != 0 or not found:
        return None
    return tuple(int(part) for part in found.groups() if part is not None)


# ----------------------------------------------------------------------------------- shared


def _parse(url: str) -> URL:
    try:
        return make_url(url)
    except ArgumentError:
        raise BackupError(
            f"--db: {url!r} is not a database URL (e.g. sqlite:///data/legibility.sqlite)"
        ) from None


@contextmanager
def _connection(url: str) -> Iterator[Connection]:
    """A connection in a transaction (rolled back: nothing of ours is written), no pool."""
    try:
        engine = create_engine(url, poolclass=NullPool)
        connection = engine.connect()
    except SQLAlchemyError as exc:
        raise BackupError(f"--db: cannot connect to {display_url(url)}: {_first_line(exc)}") from None
    try:
        with connection.begin() as transaction:
            yield connection
            transaction.rollback()
    finally:
        connection.close()
        engine.dispose()


def _kind_of_file(path: Path) -> str | None:
    with path.open("rb") as file:
        head = file.read(len(SQLITE_MAGIC))
    if head == SQLITE_MAGIC:
        return "sqlite"
    if head.startswith(PG_DUMP_MAGIC):
        return "postgresql"
    return None


def _wrong_kind(source: Path, *, kind: str | None, wanted: str) -> str:
    if kind is None:
        return f"--from: {source} is neither a SQLite backup nor a PostgreSQL dump: give a file `legibility backup` wrote"
    return (
        f"--from: {source} is {_KINDS[kind]}, not {_KINDS[wanted]}: "
        f"restore it into a {'sqlite:///' if kind == 'sqlite' else 'postgresql://'} URL"
    )


def _fsync(path: Path) -> None:
    """Onto the disk before the rename makes it the backup (a directory: the rename itself)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [exc.__class__.__name__])[0]
