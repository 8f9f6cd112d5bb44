"""The learners a process keeps between answers (server.runs.learners): used only while the run's
row holds exactly the text they wrote. A resolution that is rolled back, and another server
process answering the same runs, leave the next answer training from the stored state: every
run equals the offline replay of its stored feedback, bit for bit."""

from __future__ import annotations

import asyncio
import base64
import json
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from legibility.learner import StepLearner
from server.db import Database
from server.errors import ApiError
from server.models import Feedback, Run, utcnow
from server.participants.answers import submit_response
from server.participants.identity import join
from server.participants.schemas import JoinRequest, ResponseRequest
from server.participants.tasks import next_task
from server.runs import learners
from server.runs.service import replay_feedback
from server.studies.configs_schema import LearningStudyConfig
from server.studies.service import create_study
from tests.factories import ADMIN
from tests.servers import Server, free_port

STUDY = {
    "kind": "learning", "slug": "cache", "environment": "env1", "episodes": 2, "seed": 5,
    "conditions": [{"observer": "human", "runs": 2}],
    "human_feedback": {"judged_episodes": "all", "lease_seconds": 60},
    "tasks_per_participant": 10_000,
}  # fmt: skip


def assert_runs_equal_their_replay(session: Session) -> int:
    """Every run's stored Q-table and counters are the replay of its feedback rows; how many rows."""
    total = 0
    for run in session.scalars(select(Run)).all():
        o_hats = session.scalars(select(Feedback.o_hat).where(Feedback.run_id == run.id).order_by(Feedback.seq)).all()
        seqs = session.scalars(select(Feedback.seq).where(Feedback.run_id == run.id).order_by(Feedback.seq)).all()
        state = json.loads(run.state)
        replayed = replay_feedback(state, list(o_hats))
        assert list(seqs) == list(range(run.steps_trained)) == list(range(replayed.steps_trained))
        assert np.array_equal(replayed.q.ravel(), np.frombuffer(base64.b64decode(state["q"]), dtype="<f8"))
        assert replayed.to_json() == StepLearner.from_json(run.state).to_json()
        total += len(o_hats)
    return total


@pytest.fixture
def parses(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """The state texts the cache parsed (a learner it kept is used without parsing)."""
    seen: list[str] = []
    parse = StepLearner.from_json

    def counting(text: str | bytes) -> StepLearner:
        seen.append(str(text))
        return parse(text)

    monkeypatch.setattr(learners.StepLearner, "from_json", counting)
    monkeypatch.setattr(learners, "LEARNERS", learners.LearnerCache())
    monkeypatch.setattr("server.runs.service.LEARNERS", learners.LEARNERS)
    yield seen


async def _answer_async(db: Database, token: str, *, then_refuse: bool = False) -> Any:
    """One answer to the participant's task as the routes run it (``Database.run``); with
    ``then_refuse`` the unit raises after the answer resolved its snippet (it is rolled back)."""
    task = await db.run(lambda s: next_task(s, token=token, now=utcnow()))
    if task["status"] != "task":
        return task["status"]
    body = ResponseRequest(response_id=uuid.uuid4().hex, task_id=task["task"]["id"], goal=0)

    def submit(session: Session) -> Any:
        result = submit_response(session, token=token, body=body, now=utcnow())
        if then_refuse:
            raise ApiError(409, "refused", "refused after the answer was counted")
        return result

    return await db.run(submit)


def _answer(db: Database, token: str) -> Any:
    return asyncio.run(_answer_async(db, token))


async def _refused_beside(db: Database, refused: str, other: str) -> list[Any]:
    """Two answers queued in the same turns of the loop (one group), the first refused after it
    resolved its snippet: undone alone (PostgreSQL: its savepoint; SQLite: the group runs again
    one unit at a time, server.db)."""
    outcomes = await asyncio.gather(
        _answer_async(db, refused, then_refuse=True), _answer_async(db, other), return_exceptions=True
    )
    return list(outcomes)


def test_a_rolled_back_resolution_leaves_the_next_answer_training_from_the_stored_state(database_url, parses):
    db = Database(database_url)
    try:
        with db.transaction() as session:
            create_study(session, config=LearningStudyConfig.model_validate(STUDY), now=utcnow())
        tokens = []
        for _ in range(2):
            with db.transaction() as session:
                joined = join(session, slug="cache", request=JoinRequest(consent=True), token=None, now=utcnow())
                tokens.append(joined["token"])
        token, other = tokens
        assert len(learners.LEARNERS) == 2  # creating the runs kept their learners
        for _ in range(6):
            assert _answer(db, token) != "done"
        assert parses == []  # each answer found the learner the one before kept
        with db.read() as session:
            before = {r.id: r.state for r in session.scalars(select(Run)).all()}
        with pytest.raises(ApiError, match="refused"):
            asyncio.run(_answer_async(db, token, then_refuse=True))
        with db.read() as session:
            assert {r.id: r.state for r in session.scalars(select(Run)).all()} == before  # nothing stored
        # refused beside another answer: it alone is undone
        refused, stored = asyncio.run(_refused_beside(db, token, other))
        assert isinstance(refused, ApiError) and isinstance(stored, dict), (refused, stored)
        with db.read() as session:
            after = {r.id: r.state for r in session.scalars(select(Run)).all()}
        assert sum(after[i] != before[i] for i in before) == 1  # the other answer's run moved on
        # the refused units kept their learners, ahead of the rows: never used
        answers = 0
        while _answer(db, token) != "done":
            answers += 1
        assert answers > 10
        # the stored states of the refused answers' runs, parsed once for each refusal (SQLite ran
        # the refused unit of the group twice: in the group, and again alone)
        assert 1 <= len(parses) <= 3 and set(parses) <= set(before.values()), len(parses)
        with db.read() as session:
            assert assert_runs_equal_their_replay(session) > 2 * answers
            assert all(r.status == "done" for r in session.scalars(select(Run)).all())
    finally:
        db.dispose()


def test_two_server_processes_answering_the_same_runs_each_train_from_the_stored_state(tmp_path):
    """One participant's answers to a one-run study alternate between two `legibility serve`
    processes on one SQLite file: each process's kept learner is behind the row at every answer
    it gets (with two runs, each run could go to one process only)."""
    url = f"sqlite:///{tmp_path / 'two.sqlite'}"
    first, second = Server(url, free_port()), Server(url, free_port())
    first.start()
    try:
        second.start()
        study = {**STUDY, "conditions": [{"observer": "human", "runs": 1}]}
        created = httpx.post(f"{first.base}/api/v1/admin/studies", json=study, headers=ADMIN, timeout=30)
        assert created.status_code == 201, created.text
        joined = httpx.post(f"{first.base}/api/v1/studies/cache/participants", json={"consent": True}, timeout=10)
        headers = {"Authorization": f"Bearer {joined.json()['token']}"}
        answers = 0
        for turn in range(10_000):
            base = (first, second)[turn % 2].base
            task = httpx.get(f"{base}/api/v1/participant/task", headers=headers, timeout=10).json()
            if task["status"] == "done":
                break
            assert task["status"] == "task", task
            body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": turn % 3 % 2}
            posted = httpx.post(f"{base}/api/v1/participant/responses", json=body, headers=headers, timeout=10)
            assert posted.status_code == 200, posted.text
            answers += 1
        assert answers > 10
    finally:
        second.stop()
        first.stop()
    db = Database(url)
    try:
        with db.read() as session:
            assert all(r.status == "done" for r in session.scalars(select(Run)).all())
            assert assert_runs_equal_their_replay(session) > answers
    finally:
        db.dispose()


def test_the_cache_is_bounded_and_hands_a_learner_out_once():
    cache = learners.LearnerCache(size=2)
    from legibility.environment import PRESETS

    made = [StepLearner(PRESETS["env1"], seed=0, run=i, episodes=1) for i in range(3)]
    for i, learner in enumerate(made):
        cache.keep("db", i, state=learner.to_json(), learner=learner)
    assert len(cache) == 2
    assert cache.take("db", 1, state=made[1].to_json()) is made[1]
    assert cache.take("db", 1, state=made[1].to_json()) is not made[1]  # taken: parsed now
    assert cache.take("db", 0, state=made[0].to_json()) is not made[0]  # the oldest went first
    assert cache.take("other", 2, state=made[2].to_json()) is not made[2]  # another database's run 2
    assert cache.take("db", 2, state=made[2].to_json()[:-1] + " }") is not made[2]  # another text
