"""Races on the participant hot path (issue 13's independent review): real `legibility serve`
processes on PostgreSQL, with a row held from outside to open the window a busy server
opens by itself. In CI a missing PostgreSQL is a failure, not a skip."""

from __future__ import annotations

import threading
import time
import uuid

import httpx
import pytest
from sqlalchemy import text

from tests.factories import ADMIN
from tests.servers import postgres_server, sql


@pytest.fixture(scope="module")
def server():
    with postgres_server(workers=2, suite="the race tests") as srv:
        yield srv


def create(server, slug: str, *, guesses: int = 2, **extra) -> None:
    config = {"kind": "learning", "slug": slug, "environment": "env1", "episodes": 2, "seed": 5,
              "conditions": [{"observer": "human", "runs": 1}],
              "human_feedback": {"judged_episodes": [0], "guesses_per_snippet": guesses}, **extra}  # fmt: skip
    response = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=60)
    assert response.status_code == 201, response.text


def join(server, slug: str, pid: str) -> dict[str, str]:
    body = {"consent": True, "PROLIFIC_PID": pid, "SESSION_ID": f"s-{pid}"}
    response = httpx.post(f"{server.base}/api/v1/studies/{slug}/participants", json=body, timeout=30)
    assert response.status_code == 200, response.text
    return {"Authorization": f"Bearer {response.json()['token']}"}


def snippet_of(server, task_id: str) -> int:
    rows = sql(server, "SELECT snippet_id FROM assignments WHERE public_id = :t", t=task_id)
    return int(rows[0][0])


class Held:
    """A snippet row locked FOR UPDATE by another connection until ``release()``."""

    def __init__(self, server, snippet_id: int) -> None:
        self.conn = server.engine.connect()
        self.transaction = self.conn.begin()
        self.conn.execute(text("SELECT id FROM snippets WHERE id = :id FOR UPDATE"), {"id": snippet_id})

    def release(self) -> None:
        self.transaction.commit()
        self.conn.close()


def answer_in_background(server, headers, task_id: str) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def post() -> None:
        body = {"response_id": uuid.uuid4().hex, "task_id": task_id, "goal": 0}
        with httpx.Client(base_url=server.base, timeout=60) as client:
            out["response"] = client.post("/api/v1/participant/responses", json=body, headers=headers)

    thread = threading.Thread(target=post)
    thread.start()
    return thread, out


@pytest.mark.parametrize("guesses", [2, 1])
def test_an_answer_in_flight_while_its_participant_withdraws_leaves_nothing(server, guesses):
    """A participant withdraws (second device, or the page's withdraw button) while an answer
    of theirs waits for its snippet's row lock. The two take turns on the participant's row:
    the answer is stored first and the withdrawal then deletes it (taking the guess back, or,
    on a resolved snippet, flagging it and the feedback it trained), or the withdrawal comes
    first and the answer is refused. Either way nothing of it is left unflagged."""
    create(server, f"withdraw-race-{guesses}", guesses=guesses)
    headers = join(server, f"withdraw-race-{guesses}", f"leaver-{guesses}")
    task = httpx.get(f"{server.base}/api/v1/participant/task", headers=headers, timeout=30).json()
    assert task["status"] == "task", task
    snippet_id = snippet_of(server, task["task"]["id"])
    held = Held(server, snippet_id)
    releasing = threading.Timer(2.0, held.release)  # the other transaction ends, as one does
    try:
        thread, out = answer_in_background(server, headers, task["task"]["id"])
        time.sleep(1.0)  # the answer is authenticated and waits for the snippet's row lock
        releasing.start()
        with httpx.Client(base_url=server.base, timeout=30) as client:  # another worker takes it
            withdrawn = client.post("/api/v1/participant/withdraw", headers=headers)
        assert withdrawn.status_code == 200, withdrawn.text
    finally:
        releasing.join(10)
    thread.join(60)
    status = sql(server, "SELECT p.status FROM participants p JOIN identities i ON i.participant_id = p.id "
                 "WHERE i.external_id = :pid", pid=f"leaver-{guesses}")  # fmt: skip
    stored = sql(server, "SELECT count(*) FROM responses WHERE snippet_id = :id", id=snippet_id)[0][0]
    (kept,) = sql(server, "SELECT guesses - withdrawn_guesses FROM snippets WHERE id = :id", id=snippet_id)
    unflagged = sql(server, "SELECT count(*) FROM feedback WHERE snippet_id = :id AND source = 'participant' "
                    "AND withdrawn_guesses = 0", id=snippet_id)[0][0]  # fmt: skip
    assert status == [("withdrawn",)]
    assert out["response"].status_code in (200, 409), out["response"].text
    assert withdrawn.json()["deleted_responses"] == (1 if out["response"].status_code == 200 else 0)
    assert (stored, kept[0], unflagged) == (0, 0, 0)


def test_one_answer_sent_twice_at_once_is_acknowledged_twice(server):
    """Two tabs of one browser share the outbox (localStorage) and flush it at once: the same
    response_id reaches two workers together. Both hear "stored", one of them ``duplicate``
    (the page would file a 409 as refused): the second waits for the first on the
    participant's row and then finds its answer."""
    create(server, "twice")
    headers = join(server, "twice", "two-tabs")
    task = httpx.get(f"{server.base}/api/v1/participant/task", headers=headers, timeout=30).json()
    assert task["status"] == "task", task
    snippet_id = snippet_of(server, task["task"]["id"])
    body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": 0}
    out: list[httpx.Response] = []

    def post() -> None:
        with httpx.Client(base_url=server.base, timeout=60) as client:
            out.append(client.post("/api/v1/participant/responses", json=body, headers=headers))

    held = Held(server, snippet_id)
    try:
        threads = [threading.Thread(target=post) for _ in range(2)]
        for thread in threads:
            thread.start()
            time.sleep(0.5)  # each is past its existence check, waiting for the row lock
    finally:
        held.release()
    for thread in threads:
        thread.join(60)
    assert sql(server, "SELECT count(*) FROM responses WHERE response_id = :r", r=body["response_id"]) == [
        (1,)
    ]
    assert sorted(r.status_code for r in out) == [200, 200], [r.text for r in out]
    assert sorted(r.json()["duplicate"] for r in out) == [False, True]


@pytest.fixture(scope="module")
def quick_timeout_server():
    """One worker whose lock waits give up after 3 s (LEGIBILITY_LOCK_TIMEOUT_MS)."""
    with postgres_server(
        workers=1, suite="the race tests", env={"LEGIBILITY_LOCK_TIMEOUT_MS": "3000"}
    ) as srv:
        yield srv


def test_an_answer_whose_snippet_stays_locked_is_answered_503_busy(quick_timeout_server):
    """A lock wait past lock_timeout is a 503 busy with Retry-After (server/app.py _busy; the
    page retries it), and nothing is stored: the driver's own errors reach the app as
    SQLAlchemy's (server/driver.py)."""
    server = quick_timeout_server
    create(server, "locked")
    headers = join(server, "locked", "waiter")
    task = httpx.get(f"{server.base}/api/v1/participant/task", headers=headers, timeout=30).json()
    snippet_id = snippet_of(server, task["task"]["id"])
    held = Held(server, snippet_id)
    try:
        thread, out = answer_in_background(server, headers, task["task"]["id"])
        thread.join(30)
    finally:
        held.release()
    response = out["response"]
    assert response.status_code == 503, response.text
    assert response.json()["error"] == "busy" and "Retry-After" in response.headers
    assert sql(server, "SELECT count(*) FROM responses") == [(0,)]


def test_two_devices_answering_their_shared_task_at_once_get_a_stored_and_a_409(server):
    """Two devices of one participant share the running lease (GET /participant/task gives
    both the same task) and both answer it at once, with their own response_ids. One is
    stored; the other is refused with a 409 that the page files as refused, and the snippet
    counts one guess."""
    create(server, "devices-answer")
    body = {"consent": True, "PROLIFIC_PID": "phones", "SESSION_ID": "s-phones"}
    tokens = [httpx.post(f"{server.base}/api/v1/studies/devices-answer/participants", json=body, timeout=30)
              .json()["token"] for _ in range(2)]  # fmt: skip
    devices = [{"Authorization": f"Bearer {t}"} for t in tokens]
    tasks = [
        httpx.get(f"{server.base}/api/v1/participant/task", headers=h, timeout=30).json() for h in devices
    ]
    assert tasks[0]["task"]["id"] == tasks[1]["task"]["id"]
    snippet_id = snippet_of(server, tasks[0]["task"]["id"])
    held = Held(server, snippet_id)
    try:
        pending = []
        for headers in devices:
            pending.append(answer_in_background(server, headers, tasks[0]["task"]["id"]))
            time.sleep(0.5)
    finally:
        held.release()
    for thread, _out in pending:
        thread.join(60)
    codes = sorted(out["response"].status_code for _thread, out in pending)
    assert codes == [200, 409], [out["response"].text for _thread, out in pending]
    assert sql(server, "SELECT count(*), sum(guesses) FROM snippets WHERE id = :id", id=snippet_id) == [
        (1, 1)
    ]


def test_a_worker_whose_database_connection_was_dropped_serves_the_next_request(server):
    """PostgreSQL drops the server's connections (a restart or failover, idle_session_timeout,
    an administrator's pg_terminate_backend) between two requests of a participant. The next
    request is served: a worker checks its loop's connection before each group (server/db.py
    _dropped) and opens a new one."""
    create(server, "dropped")
    headers = join(server, "dropped", "reconnect")
    task = f"{server.base}/api/v1/participant/task"
    for _ in range(4):  # the workers' loop connections are open
        assert httpx.get(task, headers=headers, timeout=30).status_code == 200
    sql(server, "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = current_database() AND pid <> pg_backend_pid()")  # fmt: skip
    server.engine.dispose()
    answers = [httpx.get(task, headers=headers, timeout=30) for _ in range(4)]
    assert [a.status_code for a in answers] == [200] * 4, [a.text for a in answers]
