"""A SQLite database whose write lock another
program holds (a `sqlite3` shell in a transaction, a backup tool) past the busy timeout.

The app answers SQLAlchemy's "database is locked" with ``503 busy`` and ``Retry-After``
(``server.app._busy``). But a group of units of work begins its transaction on the driver
(``server.db`` ``_on_begin``: ``BEGIN IMMEDIATE`` on the sqlite3 connection), so the error
is sqlite3's own ``OperationalError``, which no handler knows: the participant gets a
plain-text ``500 Internal Server Error`` and the server logs a crash.

The busy timeout is lowered here (an extra connect listener) so the test waits 0.3 s, not 30.
"""

from __future__ import annotations

import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.exc import IntegrityError, OperationalError

import server.db
from server.app import create_app
from server.migrate import upgrade
from server.settings import Settings
from tests.factories import ADMIN_TOKEN, create, learning_config


@contextmanager
def client_on(path: Path) -> Iterator[TestClient]:
    settings = Settings(database_url=f"sqlite:///{path}", admin_token=ADMIN_TOKEN, background_worker=False)
    with TestClient(create_app(settings), raise_server_exceptions=False, follow_redirects=False) as client:
        yield client

TASK = "/api/v1/participant/task"
RESPONSES = "/api/v1/participant/responses"


@pytest.fixture
def short_busy_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    made = server.db.make_engine

    def with_short_timeout(url: str, **kwargs: Any) -> Any:
        engine = made(url, **kwargs)

        @event.listens_for(engine, "connect")
        def _short(dbapi_connection: Any, _record: Any) -> None:
            dbapi_connection.execute("PRAGMA busy_timeout=300")

        return engine

    monkeypatch.setattr(server.db, "make_engine", with_short_timeout)


def test_a_write_lock_held_elsewhere_is_answered_503_busy_not_500(tmp_path: Path, short_busy_timeout):
    path = tmp_path / "busy.sqlite"
    upgrade(f"sqlite:///{path}")
    with client_on(path) as client:
        create(client, learning_config(conditions=[{"observer": "human", "runs": 1}]))
        token = client.post("/api/v1/studies/study/participants", json={"consent": True}).json()["token"]
        headers = {"authorization": f"Bearer {token}"}
        assert client.get(TASK, headers=headers).status_code == 200
        holder = sqlite3.connect(path, isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")  # another program's write transaction
        try:
            busy = client.get(TASK, headers=headers)
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert busy.status_code == 503, (busy.status_code, busy.headers.get("content-type"), busy.text[:200])
        assert busy.json()["error"] == "busy" and busy.headers["retry-after"] == "1"
        assert client.get(TASK, headers=headers).status_code == 200  # and it serves again


def test_an_answer_sent_within_its_lease_is_not_refused_for_the_time_it_waited_for_the_lock(tmp_path: Path):
    """The moment of an answer is read inside its unit of work (``now=utcnow()`` in the routes'
    ``work``), after the unit waited for the write lock: an answer that arrived
    0.2 s into a 1 s lease, while another program held the lock for 1.5 s, is refused
    ``410 task_expired``, and the page's outbox drops a 410 (README, "The outbox"): the answer
    is lost though it came in time. Expected: judged by when it arrived, stored."""
    path = tmp_path / "late.sqlite"
    upgrade(f"sqlite:///{path}")
    config = learning_config(
        conditions=[{"observer": "human", "runs": 1}],
        human_feedback={"judged_episodes": [0], "lease_seconds": 1},
    )
    with client_on(path) as client:
        create(client, config)
        token = client.post("/api/v1/studies/study/participants", json={"consent": True}).json()["token"]
        headers = {"authorization": f"Bearer {token}"}
        task = client.get(TASK, headers=headers).json()
        assert task["status"] == "task"
        holder = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        holder.execute("BEGIN IMMEDIATE")  # another program's write transaction, 1.5 s long
        release = threading.Timer(1.5, lambda: holder.execute("ROLLBACK"))
        release.start()
        try:
            time.sleep(0.2)
            body = {"response_id": "answered-in-time", "task_id": task["task"]["id"], "goal": 0}
            answered = client.post("/api/v1/participant/responses", json=body, headers=headers)
        finally:
            release.join()
            holder.close()
        assert answered.status_code == 200, answered.text


def test_while_another_program_holds_the_write_lock_the_server_keeps_serving(tmp_path: Path):
    """The event loop's connection never sleeps in SQLite's busy handler: an answer waiting for
    a lock another program holds waits on the SQLite thread, and the server answers others
    meanwhile (here: a second participant's next task, whose lease is theirs already, and the
    health check); once the lock is released the answer is stored."""
    path = tmp_path / "held.sqlite"
    upgrade(f"sqlite:///{path}")
    with client_on(path) as client:
        create(client, learning_config(conditions=[{"observer": "human", "runs": 2}]))
        people = []
        for _ in range(2):
            token = client.post("/api/v1/studies/study/participants", json={"consent": True}).json()["token"]
            people.append({"authorization": f"Bearer {token}"})
        tasks = [client.get(TASK, headers=who).json()["task"] for who in people]
        holder = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        holder.execute("BEGIN IMMEDIATE")
        answered: list[Any] = []
        body = {"response_id": "while-held", "task_id": tasks[0]["id"], "goal": 0}
        sender = threading.Thread(
            target=lambda: answered.append(
                client.post("/api/v1/participant/responses", json=body, headers=people[0])
            )
        )
        try:
            sender.start()
            time.sleep(0.3)  # the answer is waiting for the lock by now
            asked = time.monotonic()
            assert client.get("/api/v1/health").status_code == 200
            # answered at once: a loop asleep in the busy handler would answer after its 30 s
            assert time.monotonic() - asked < 5
            assert not answered  # still waiting: the lock is held...
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        sender.join(timeout=30)
        assert answered and answered[0].status_code == 200, answered
        again = client.post("/api/v1/participant/responses", json=body, headers=people[0]).json()
        assert again["duplicate"] is True  # stored once


def _failing(exc: BaseException) -> Any:
    async def run(work: Any, **_options: Any) -> Any:  # as Database.run (committed=...)
        raise exc

    return run


UNIT_ERRORS = {
    "conflict": (IntegrityError("INSERT", {}, Exception("UNIQUE constraint failed")), 409),
    "busy": (OperationalError("UPDATE", {}, Exception("database is locked")), 503),
    "a bug": (RuntimeError("boom"), 500),
}


@pytest.mark.parametrize("kind", UNIT_ERRORS)
def test_an_error_of_the_unit_of_work_is_answered_by_the_apps_handlers(tmp_path: Path, kind: str):
    """A race (409 conflict), a busy database (503 busy, Retry-After) and a bug (500) on both of
    the participant's routes, whatever raised it inside ``Database.run``."""
    path = tmp_path / "errors.sqlite"
    upgrade(f"sqlite:///{path}")
    exc, status = UNIT_ERRORS[kind]
    with client_on(path) as client:
        create(client, learning_config(conditions=[{"observer": "human", "runs": 1}]))
        token = client.post("/api/v1/studies/study/participants", json={"consent": True}).json()["token"]
        headers = {"authorization": f"Bearer {token}"}
        task = client.get(TASK, headers=headers).json()["task"]
        client.app.state.db.run = _failing(exc)  # type: ignore[attr-defined]
        body = {"response_id": uuid.uuid4().hex, "task_id": task["id"], "goal": 0}
        answers = [client.get(TASK, headers=headers), client.post(RESPONSES, json=body, headers=headers)]
    assert [a.status_code for a in answers] == [status, status]
    if kind != "a bug":
        assert all(a.headers["content-type"] == "application/json" for a in answers)
    if kind == "busy":
        assert all(a.json()["error"] == "busy" and a.headers["retry-after"] == "1" for a in answers)
