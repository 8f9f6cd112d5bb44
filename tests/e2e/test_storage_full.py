"""A disk that fills up under a running `legibility serve`, for real: the serving process's
file size limit is lowered (util-linux ``prlimit --pid``: Python ignores SIGXFSZ, so SQLite's
writes past the limit fail with EFBIG) while participants answer, then raised again.

Every refused request must be a JSON 503 storage_unavailable with Retry-After (never a
plain-text 500), the failure logged once per episode with no traceback per request, and
once the limit is raised answering resumes by itself: every acknowledged answer is stored
exactly once, and no refused one is.
"""

from __future__ import annotations

import itertools
import shutil
import sqlite3
import subprocess
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.storage import Episode
from tests.factories import ADMIN, learning_config
from tests.servers import Server, free_port

pytestmark = pytest.mark.skipif(shutil.which("prlimit") is None, reason="needs util-linux prlimit")



def monotone_paths(count: int) -> list[list[list[int]]]:
    """``count`` different shortest paths of env1 from the start (8, 4) to the target (2, 7)."""
    paths = []
    for rights in itertools.combinations(range(9), 3):
        cell, path = [8, 4], [[8, 4]]
        for move in range(9):
            cell = [cell[0], cell[1] + 1] if move in rights else [cell[0] - 1, cell[1]]
            path.append(cell)
        paths.append(path)
    return paths[:count]


#: 60 trajectories: 60 tasks for each participant (a person judges one prefix of each), more than
#: the test answers however the load paces it.
STUDY: dict[str, Any] = {
    "kind": "judgement", "slug": "full", "environment": "env1", "tasks_per_participant": 60,
    "prefix_fractions": [0.4, 0.6, 0.8], "trajectories": [{"path": path} for path in monotone_paths(60)],
}  # fmt: skip
#: Learners whose snippets nobody answers: past each deadline the background worker answers
#: for people and advances the run, so it writes all along (and fails too).
UNANSWERED = learning_config(
    slug="unanswered", episodes=2000, conditions=[{"observer": "human", "runs": 2}],
    human_feedback={"judged_episodes": "all", "deadline_seconds": 0.05, "reuse_identical_prefixes": False},
)  # fmt: skip
PARTICIPANTS = 8


def set_file_size_limit(pid: int, limit: int | str) -> None:
    """The soft limit only: raising a hard limit again would take privileges."""
    subprocess.run(["prlimit", "--pid", str(pid), f"--fsize={limit}:"], check=True)


class Person:
    """A participant over HTTP who remembers every answer and what the server said to it."""

    def __init__(self, base: str, pid: str) -> None:
        self.http = httpx.Client(base_url=base, timeout=30)
        joined = self.http.post("/api/v1/studies/full/participants", json={"consent": True, "PROLIFIC_PID": pid})
        assert joined.status_code == 200, joined.text
        self.http.headers["Authorization"] = f"Bearer {joined.json()['token']}"
        self.task: dict[str, Any] | None = None
        self.pending: dict[str, Any] | None = None  # an answer refused, to be sent again later
        self.acknowledged: set[str] = set()
        self.refused: list[httpx.Response] = []

    def step(self, *, resend: bool) -> None:
        """Send the refused answer again (``resend``), or ask for a task and answer it."""
        if self.pending is not None:
            if not resend:
                return
            body = self.pending
        else:
            if self.task is None:
                got = self.http.get("/api/v1/participant/task")
                if got.status_code != 200:
                    self.refused.append(got)
                    return
                assert got.json()["status"] == "task", got.text
                self.task = got.json()
            body = {"response_id": uuid.uuid4().hex, "task_id": self.task["task"]["id"], "goal": 0}
        answered = self.http.post("/api/v1/participant/responses", json=body)
        if answered.status_code == 200:
            self.acknowledged.add(body["response_id"])
            self.task = self.pending = None
        else:
            self.refused.append(answered)
            self.pending = body


def drive(people: list[Person], *, until: Any, seconds: float, resend: bool) -> None:
    """Everyone takes steps at once until ``until()`` holds (or the time is up)."""
    deadline = time.monotonic() + seconds
    with ThreadPoolExecutor(len(people)) as pool:
        while not until() and time.monotonic() < deadline:
            list(pool.map(lambda person: person.step(resend=resend), people))


def file_sizes(path: Path) -> dict[str, int]:
    return {suffix: Path(f"{path}{suffix}").stat().st_size for suffix in ("", "-wal") if Path(f"{path}{suffix}").exists()}


def test_a_full_disk_answers_503_json_logs_once_and_loses_nothing(tmp_path):
    path = tmp_path / "study.sqlite"
    server = Server(f"sqlite:///{path}", free_port())
    server.start()
    assert server.proc is not None and server.proc.stderr is not None
    log: list[str] = []  # drained all along: a pipe left full would block the server
    reader = threading.Thread(target=lambda: log.extend(line.decode() for line in server.proc.stderr), daemon=True)
    reader.start()
    try:
        for config in (STUDY, UNANSWERED):
            created = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
            assert created.status_code == 201, created.text
        people = [Person(server.base, f"p{i}") for i in range(PARTICIPANTS)]
        for person in people:
            person.step(resend=False)
        assert all(person.acknowledged for person in people)

        # The disk fills: the write-ahead log copied into the database (no room left there)
        # and restarted from empty, the limit a few pages above the database's size.
        with sqlite3.connect(path) as db:
            db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        limit = path.stat().st_size + 16 * 4096
        set_file_size_limit(server.proc.pid, limit)
        before = sum(len(person.acknowledged) for person in people)
        drive(people, until=lambda: sum(len(p.refused) for p in people) >= 40, seconds=15, resend=True)
        refused = [response for person in people for response in person.refused]
        assert len(refused) >= 40, f"writes never failed under a {limit}-byte limit: {file_sizes(path)}"
        for response in refused:  # every refusal is JSON, retryable, and says why
            assert response.status_code == 503, (response.status_code, response.text[:300])
            assert response.headers["content-type"] == "application/json", response.text[:300]
            assert response.json()["error"] == "storage_unavailable", response.text
            assert int(response.headers["retry-after"]) > 0
        # a route outside the answer loop (joining) refuses the same way
        joined = httpx.post(f"{server.base}/api/v1/studies/full/participants", json={"consent": True, "PROLIFIC_PID": "late"})
        assert (joined.status_code, joined.json()["error"]) == (503, "storage_unavailable"), joined.text
        assert "retry-after" in joined.headers
        # half the refused answers are sent again once the disk has room; the others never
        unsent = {p.pending["response_id"] for p in people[: PARTICIPANTS // 2] if p.pending is not None}
        for person in people[: PARTICIPANTS // 2]:
            person.pending = None

        set_file_size_limit(server.proc.pid, "unlimited")
        acknowledged_then = sum(len(person.acknowledged) for person in people)
        drive(people, until=lambda: sum(len(p.acknowledged) for p in people) >= acknowledged_then + 3 * PARTICIPANTS,
              seconds=15, resend=True)  # fmt: skip
        resumed = sum(len(person.acknowledged) for person in people) - acknowledged_then
        assert resumed >= 3 * PARTICIPANTS, f"answering did not resume: {resumed} answers stored after"
        assert all(person.pending is None for person in people), "a refused answer was not taken when resent"
        assert before < acknowledged_then + resumed
        time.sleep(Episode.QUIET_SECONDS + 0.5)  # the episode ends at a write after a quiet spell
        drive(people, until=lambda: False, seconds=0.1, resend=True)
    finally:
        server.stop()
        reader.join(timeout=10)

    acknowledged = {rid for person in people for rid in person.acknowledged}
    with sqlite3.connect(path) as db:
        stored = [row[0] for row in db.execute("SELECT response_id FROM responses")]
    assert len(stored) == len(set(stored)), "an answer was stored twice"
    assert set(stored) == acknowledged, (
        f"{len(set(stored) - acknowledged)} stored but never acknowledged, "
        f"{len(acknowledged - set(stored))} acknowledged but not stored"
    )
    assert not unsent & set(stored), "a refused answer that was never sent again is stored"

    text = "".join(log)
    assert "Traceback" not in text, text[-3000:]
    # one line when the failure starts and one when it ends, never one per refusal
    for who in ("requests", "background worker"):
        # (after the log format's level prefix: "ERROR:    requests: SQLite: ...")
        started = [line for line in log if f" {who}: SQLite: " in f" {line}"]
        ended = [line for line in log if f" {who}: the database works again" in f" {line}"]
        assert len(started) == len(ended) == 1, text[-3000:]
