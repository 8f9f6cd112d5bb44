"""Reads (exports, the dashboard, analysis) never hold up participants' writes (issue 12 item 8)."""

from __future__ import annotations

import threading
import time
from datetime import date

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import DBAPIError

from server.db import Database
from server.models import RefusalCount, Response, Study
from tests.factories import ADMIN, Participant, create, learning_config


def db_of(client) -> Database:
    return client.app.state.db


def _hold_read(db: Database, opened: threading.Event, release: threading.Event, seen: list[int]) -> None:
    with db.read() as session:
        seen.append(session.scalar(select(func.count()).select_from(Response)) or 0)
        opened.set()
        release.wait(20)  # a long export or analysis, its transaction still open
        seen.append(session.scalar(select(func.count()).select_from(Response)) or 0)


@pytest.mark.parametrize("reader", ["same process", "another process's connection"])
def test_a_long_read_does_not_block_an_answer(app_client, database_url, reader):
    create(app_client, learning_config(tasks_per_participant=3))
    p = Participant(app_client, "study")
    task = p.task()
    db = db_of(app_client) if reader == "same process" else Database(database_url)
    opened, release, seen = threading.Event(), threading.Event(), []
    holder = threading.Thread(target=_hold_read, args=(db, opened, release, seen))
    holder.start()
    try:
        assert opened.wait(10)
        t0 = time.monotonic()
        answered = p.answer(task)
        elapsed = time.monotonic() - t0
        assert holder.is_alive()  # the read is still open while the answer was stored
    finally:
        release.set()
        holder.join(20)
        if db is not db_of(app_client):
            db.dispose()
    assert answered.status_code == 200, answered.text
    assert elapsed < 5, f"the answer waited {elapsed:.1f} s for the read"
    with db_of(app_client).read() as session:
        assert session.scalar(select(func.count()).select_from(Response)) == 1
    if database_url.startswith("sqlite"):
        assert seen == [0, 0]  # the reader kept its snapshot; the write went in beside it


def test_the_dashboard_and_export_answer_while_a_read_is_open(app_client):
    create(app_client, learning_config(tasks_per_participant=3))
    db = db_of(app_client)
    opened, release, seen = threading.Event(), threading.Event(), []
    holder = threading.Thread(target=_hold_read, args=(db, opened, release, seen))
    holder.start()
    try:
        assert opened.wait(10)
        for path in ("/api/v1/admin/studies/study", "/api/v1/admin/studies/study/export?format=json"):
            assert app_client.get(path, headers=ADMIN).status_code == 200
        p = Participant(app_client, "study")  # a join writes: it does not wait either
        assert p.answer(p.task()).status_code == 200
    finally:
        release.set()
        holder.join(20)


def test_a_read_never_writes(app_client, database_url):
    create(app_client, learning_config())
    db = db_of(app_client)
    try:
        with db.read() as session:
            study_id = session.scalar(select(Study.id))
            session.add(RefusalCount(study_id=study_id, day=date(2000, 1, 1), refusals=1))
            session.flush()
    except DBAPIError as exc:  # PostgreSQL refuses a write in a READ ONLY transaction
        assert database_url.startswith("postgresql") and "read-only" in str(exc)
    else:
        assert database_url.startswith("sqlite")  # SQLite's reader is rolled back instead
    with db.read() as session:
        assert session.scalar(select(func.count()).select_from(RefusalCount)) == 0
