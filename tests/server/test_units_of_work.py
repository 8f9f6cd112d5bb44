"""Where a participant's unit of work runs (issue 13), and the driver statements' values.

On SQLite ``Database.run`` runs the work on the event loop itself while this
process's write lock is free, and queues it on the SQLite thread while another
thread holds it, so the loop keeps serving; either way it is one transaction.
"""

from __future__ import annotations

import asyncio
import itertools
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import UTC, date, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import event, func, select, text
from sqlalchemy.orm import Session

from server.db import Database, WriterLock
from server.driver import Driver, Sql
from server.errors import ApiError
from server.migrate import upgrade
from server.models import RefusalCount, Study
from tests.factories import ROOT


@pytest.fixture
def sqlite_db(tmp_path: Path):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    upgrade(url)
    db = Database(url)
    _add_a_study(db)
    yield db
    db.dispose()


def _add_a_study(db: Database) -> None:
    """The study the refusal rows belong to (``_refusal_row``)."""
    with db.transaction() as session:
        session.add(Study(slug="s", kind="learning", config={}, completion_code="C", created_at=datetime.now(UTC)))


_days = itertools.count()


def _refusal_row() -> RefusalCount:
    """A row of its own (a day of its own: one row per study and day)."""
    return RefusalCount(study_id=1, day=date(2000, 1, 1) + timedelta(days=next(_days)), refusals=1)


def _add_refusal(session: Session) -> int:
    session.add(_refusal_row())
    session.flush()
    return threading.get_ident()


def _refusals(db: Database) -> int:
    with db.read() as session:
        return session.scalar(select(func.count()).select_from(RefusalCount)) or 0


def test_a_unit_of_work_runs_on_the_event_loop_while_the_write_lock_is_free(database_url):
    db = Database(database_url)
    try:
        _add_a_study(db)

        async def main() -> tuple[int, int, int]:
            first = await db.run(_add_refusal)
            return threading.get_ident(), first, await db.run(_add_refusal)

        loop_thread, *work_threads = asyncio.run(main())
        assert work_threads == [loop_thread, loop_thread]
        assert _refusals(db) == 2  # committed, one after the other on the loop's connection
    finally:
        db.dispose()


def test_while_another_thread_writes_the_work_queues_and_the_loop_keeps_serving(sqlite_db):
    holding, release = threading.Event(), threading.Event()

    def background_writer() -> None:  # the background worker storing a long chunk
        with sqlite_db.transaction() as session:
            session.add(_refusal_row())
            holding.set()
            release.wait(10)

    writer = threading.Thread(target=background_writer)
    writer.start()
    assert holding.wait(10)

    async def main() -> tuple[int, int, int]:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.01)

        ticking = asyncio.create_task(ticker())
        running = asyncio.create_task(sqlite_db.run(_add_refusal))
        await asyncio.sleep(0.3)
        assert not running.done()  # waits for the other writer...
        ticks_while_waiting = ticks
        loop.call_later(0.05, release.set)
        work_thread = await running
        ticking.cancel()
        return ticks_while_waiting, work_thread, threading.get_ident()

    loop = asyncio.new_event_loop()
    try:
        ticks_while_waiting, work_thread, loop_thread = loop.run_until_complete(main())
    finally:
        loop.close()
        release.set()
        writer.join(10)
    assert ticks_while_waiting >= 10  # ...while the loop went on serving
    assert work_thread != loop_thread
    assert _refusals(sqlite_db) == 2  # both transactions committed, one after the other


def test_a_refused_unit_of_work_on_the_loop_writes_nothing_and_the_next_one_commits(sqlite_db):
    def refused(session: Session) -> None:
        session.add(_refusal_row())
        session.flush()
        Driver.of(session).run(
            Sql("INSERT INTO refusal_counts (study_id, day, refusals) VALUES (1, :day, 1)"), {"day": "1999-01-01"}
        )
        raise ValueError("refused")

    async def main() -> None:
        with pytest.raises(ValueError, match="refused"):
            await sqlite_db.run(refused)
        await sqlite_db.run(_add_refusal)

    asyncio.run(main())
    assert _refusals(sqlite_db) == 1


def test_driver_values_read_back_through_the_orm(database_url):
    """What the participant loop writes by hand, the ORM (export, analysis) reads as its own."""
    db = Database(database_url)
    moment = datetime(2026, 12, 15, 6, 1, 2, 7, tzinfo=UTC)
    try:
        with db.transaction() as session:
            driver = Driver.of(session)
            driver.run(
                Sql("INSERT INTO studies (slug, kind, config, status, pilot, completion_code, created_at) "
                    "VALUES (:slug, 'learning', :config, 'active', :pilot, 'C', :at)"),
                {"slug": "hand", "config": driver.json({"a": [1, 2]}), "pilot": False, "at": driver.time(moment)},
            )  # fmt: skip
            row = driver.one(
                Sql("SELECT created_at, config FROM studies WHERE slug = :slug"), {"slug": "hand"}
            )
            assert row is not None
            assert driver.read_time(row[0]) == moment
            assert driver.read_json(row[1]) == {"a": [1, 2]}
        with db.read() as session:
            study = session.scalars(select(Study).where(Study.slug == "hand")).one()
            stored = study.created_at if study.created_at.tzinfo else study.created_at.replace(tzinfo=UTC)
            assert (stored, study.config, study.pilot) == (moment, {"a": [1, 2]}, False)
            assert session.execute(text("SELECT count(*) FROM studies")).scalar() == 1
    finally:
        db.dispose()


def test_a_statement_with_a_percent_sign_is_refused_when_written():
    with pytest.raises(ValueError, match="'%'"):
        Sql("SELECT 1 WHERE 'a' LIKE 'a%'")
    assert (
        Sql("SELECT :a, :b_c FROM t WHERE x = :a").postgres == "SELECT %(a)s, %(b_c)s FROM t WHERE x = %(a)s"
    )
    assert Sql("SELECT 1", locks="FOR UPDATE").postgres == "SELECT 1 FOR UPDATE"
    assert Sql("SELECT 1", locks="FOR UPDATE").sqlite == "SELECT 1"


def test_the_background_worker_does_not_poll_an_idle_training_process(tmp_path: Path):
    """An empty training pass waits for the next interval: it once woke the next pass at once."""
    from server.runs import worker as worker_module

    url = f"sqlite:///{tmp_path / 'idle.sqlite'}"
    upgrade(url)
    db = Database(url)
    passes = 0
    original = worker_module.expire_deadlines

    def counting(db_: Database, *, limit: int = 100) -> int:
        nonlocal passes
        passes += 1
        return original(db_, limit=limit)

    worker_module.expire_deadlines = counting  # type: ignore[assignment]
    background = worker_module.BackgroundWorker(db, interval=0.2)
    try:
        background.start()
        time.sleep(3.0)
    finally:
        background.stop()
        worker_module.expire_deadlines = original  # type: ignore[assignment]
        db.dispose()
    # one pass per interval (plus the training process's start-up): ~15 in 3 s, never hundreds
    assert 5 <= passes <= 25, passes


def _count_commits(db: Database) -> list[int]:
    commits: list[int] = []
    event.listen(db.engine, "commit", lambda _connection: commits.append(1))
    return commits


def _group_of_five(
    db: Database, *, failing: Exception, after_writing: bool = True
) -> tuple[list[object], list[int], int]:
    """Five units queued in one turn of the loop, the third raising ``failing`` (after it wrote,
    or before): their outcomes, the commits counted when the callers heard back, and the rows stored."""
    _add_a_study(db)
    commits = _count_commits(db)

    def unit(fail: bool) -> Callable[[Session], int]:
        def work(session: Session) -> int:
            if fail and not after_writing:
                raise failing
            session.add(_refusal_row())
            session.flush()
            Driver.of(session).run(Sql("UPDATE studies SET pilot = :pilot"), {"pilot": fail})
            if fail:
                raise failing
            return len(commits)

        return work

    async def main() -> tuple[list[object], int]:
        outcomes = await asyncio.gather(
            *(db.run(unit(fail=i == 2)) for i in range(5)), return_exceptions=True
        )
        return outcomes, len(commits)

    outcomes, told_after = asyncio.run(main())
    with db.read() as session:
        pilot = session.scalars(select(Study.pilot)).one()
    assert pilot is False  # the failing unit's hand-written statement was undone too
    return outcomes, [told_after, len(commits)], _refusals(db)


def test_units_queued_in_one_turn_of_the_loop_commit_together(database_url):
    """Group commit: five answers arriving together cost one COMMIT, each caller hears back only
    after it, and one refused in the group (an ApiError, before it wrote, as the participant
    routes refuse) is undone alone."""
    db = Database(database_url)
    try:
        outcomes, commits, stored = _group_of_five(
            db, failing=ApiError(409, "already_answered", "no"), after_writing=False
        )
    finally:
        db.dispose()
    assert [type(o).__name__ for o in outcomes] == ["int", "int", "ApiError", "int", "int"]
    assert outcomes[0] == 0  # the work ran before the commit...
    assert commits == [1, 1]  # ...and the five were one COMMIT, done before anyone heard back
    assert stored == 4


def test_a_group_gathers_units_while_each_turn_of_the_loop_brings_more(database_url):
    """Under a burst the group goes on gathering the units of the requests read in the next
    turns of the loop, for at most ``GATHERING_TURNS`` turns; a turn that brings none commits
    it at once. Each unit returns the commits done before it ran: one group, one number."""
    db = Database(database_url)
    _add_a_study(db)
    commits = _count_commits(db)

    def unit(session: Session) -> int:
        session.add(_refusal_row())
        session.flush()
        return len(commits)

    async def arriving(turn: int) -> int:  # queued ``turn`` turns after the first
        for _ in range(turn):
            await asyncio.sleep(0)
        return await db.run(unit)

    async def main(turns: list[int]) -> list[int]:
        return await asyncio.gather(*(arriving(turn) for turn in turns))

    try:
        assert Database.GATHERING_TURNS == 3
        # two at once, then one a turn: the first five (three turns more) are one group,
        # then each later one is alone, as no unit came in the turn after it
        burst = asyncio.run(main([0, 0, 1, 2, 3, 4, 5, 6]))
        # two at once, an idle turn, one more: the idle turn committed the two
        pause = asyncio.run(main([0, 0, 2]))
        stored = _refusals(db)
    finally:
        db.dispose()
    assert burst == [0, 0, 0, 0, 0, 1, 2, 3]
    assert [n - 4 for n in pause] == [0, 0, 1]
    assert stored == 11


def test_a_unit_refused_after_it_wrote_is_undone_alone(database_url):
    """A refusal after the unit changed rows: nothing of it is stored, the other four are. On
    PostgreSQL its savepoint is rolled back, in the group's one COMMIT; on SQLite, where units
    run without savepoints, the changed rows say so and the group runs again one at a time."""
    db = Database(database_url)
    try:
        outcomes, commits, stored = _group_of_five(db, failing=ApiError(409, "already_answered", "no"))
    finally:
        db.dispose()
    assert [type(o).__name__ for o in outcomes] == ["int", "int", "ApiError", "int", "int"]
    assert commits == ([4, 4] if database_url.startswith("sqlite") else [1, 1])
    assert stored == 4


def test_a_unit_failing_otherwise_has_the_group_run_again_one_at_a_time(database_url):
    """An error the ORM may have answered by rolling back (a failed flush, a lost race): the group
    is undone and each unit commits alone; the failing one stores nothing."""
    db = Database(database_url)
    try:
        outcomes, commits, stored = _group_of_five(db, failing=RuntimeError("lost a race"))
    finally:
        db.dispose()
    assert [type(o).__name__ for o in outcomes] == ["int", "int", "RuntimeError", "int", "int"]
    assert commits == [4, 4]  # the four that succeed, one commit each
    assert stored == 4


def test_a_unit_never_sees_another_units_orm_objects_in_a_group(database_url):
    """Units of one group that stay on the driver share one session; a unit that used the ORM
    (or was refused after using it) leaves nothing in the session the next unit gets."""
    db = Database(database_url)
    sessions: list[Session] = []
    seen: list[int] = []

    def driver_only(session: Session) -> int:
        sessions.append(session)
        seen.append(len(session.identity_map) + len(session.new))
        row = Driver.of(session).one(Sql("SELECT count(*) FROM refusal_counts"), {})
        assert row is not None
        return int(row[0])

    def orm_then_refused(session: Session) -> int:
        sessions.append(session)
        session.get(Study, 1)
        session.add(_refusal_row())  # not flushed: refused before it wrote, as the participant routes refuse
        raise ApiError(409, "refused", "after using the ORM")

    def orm(session: Session) -> int:
        sessions.append(session)
        seen.append(len(session.identity_map) + len(session.new))
        session.add(_refusal_row())
        session.flush()
        return 1

    works = [driver_only, driver_only, orm_then_refused, driver_only, orm, driver_only]
    try:
        _add_a_study(db)

        async def main() -> list[object]:
            return await asyncio.gather(*(db.run(work) for work in works), return_exceptions=True)

        outcomes = asyncio.run(main())
        stored = _refusals(db)
    finally:
        db.dispose()
    assert [type(o).__name__ for o in outcomes] == ["int", "int", "ApiError", "int", "int", "int"]
    assert seen == [0, 0, 0, 0, 0]  # nobody saw an object of another unit
    assert sessions[0] is sessions[1] is sessions[2]  # untouched sessions were passed on
    assert sessions[3] is not sessions[2]  # ...a used one never
    assert sessions[5] is not sessions[4]
    assert outcomes[3] == 0 and outcomes[5] == 1  # the refused unit's row was undone, orm's stored
    assert stored == 1


def test_a_failed_commit_acknowledges_none_of_its_group(sqlite_db):
    def failing_commit(_connection: object) -> None:
        raise RuntimeError("disk full")

    event.listen(sqlite_db.engine, "commit", failing_commit)

    async def main() -> list[object]:
        return await asyncio.gather(*(sqlite_db.run(_add_refusal) for _ in range(3)), return_exceptions=True)

    outcomes = asyncio.run(main())
    event.remove(sqlite_db.engine, "commit", failing_commit)
    assert all(isinstance(o, RuntimeError) for o in outcomes)
    assert _refusals(sqlite_db) == 0

    async def again() -> int:
        return await sqlite_db.run(_add_refusal)

    asyncio.run(again())  # the loop's connection still serves
    assert _refusals(sqlite_db) == 1


def test_server_processes_queue_for_the_sqlite_write_lock_and_wake_at_its_release(tmp_path: Path):
    """Another process's write is waited out in the kernel: the waiter goes on right after the
    release (SQLite's busy handler would sleep up to 100 ms between its tries)."""
    database = str(tmp_path / "study.sqlite")
    holder = subprocess.Popen(
        [sys.executable, "-c", (
            "import sys, time; from server.db import WriterLock; lock = WriterLock(sys.argv[1]); lock.acquire(); "
            "print('held', flush=True); time.sleep(0.5); print(repr(time.time()), flush=True); lock.release()"
        ), database],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    lock = WriterLock(database)
    try:
        t0 = time.monotonic()
        assert lock.acquire(blocking=False)  # this process's threads are free: it waits for the other one
        got_it = time.time()
        waited = time.monotonic() - t0
        lock.release()
    finally:
        lock.close()
    released = float(holder.stdout.readline())
    holder.wait(10)
    assert waited >= 0.3
    assert got_it - released < 0.05


def test_another_thread_holding_the_write_lock_is_not_waited_for_when_asked_not_to(tmp_path: Path):
    lock = WriterLock(str(tmp_path / "study.sqlite"))
    try:
        holding, release = threading.Event(), threading.Event()

        def hold() -> None:
            with lock:
                holding.set()
                release.wait(10)

        thread = threading.Thread(target=hold)
        thread.start()
        assert holding.wait(10)
        assert lock.acquire(blocking=False) is False
        release.set()
        thread.join(10)
        assert lock.acquire(blocking=False) is True
        lock.release()
    finally:
        lock.close()
