"""The study server through its HTTP API, on SQLite and PostgreSQL."""

from __future__ import annotations

import base64
import io
import json
import time
import zipfile

import numpy as np
import pytest
from sqlalchemy import select, text

from legibility.observers import make_observer
from server.models import Assignment, Condition, Feedback, Identity, RefusalCount, Response, Run, Snippet
from server.runs.service import replay_feedback
from server.runs.worker import expire_deadlines, run_once
from tests.factories import ADMIN, Participant, create, learning_config


def db_of(client):
    return client.app.state.db


def stored_kind(client, task) -> str:
    """What the server knows a task is (participants are not told)."""
    with db_of(client).transaction() as session:
        return session.scalar(
            select(Snippet.kind).join(Assignment, Assignment.snippet_id == Snippet.id)
            .where(Assignment.public_id == task["task"]["id"])
        )  # fmt: skip


# ------------------------------------------------------------------ studies
def test_admin_routes_refuse_missing_or_wrong_token(app_client):
    assert app_client.get("/api/v1/admin/studies").status_code == 401
    wrong = app_client.get("/api/v1/admin/studies", headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401 and "admin token" in wrong.json()["message"]
    assert app_client.post("/api/v1/admin/studies", json=learning_config()).status_code == 401
    assert app_client.get("/api/v1/admin/studies", headers=ADMIN).json() == []


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"conditions": []}, "conditions"),
        ({"environment": "env9"}, "environment"),
        ({"environment": {"rows": 3, "cols": 3, "start": [2, 0], "goals": [[0, 0], [0, 0]]}}, "goals[1]"),
        ({"conditions": [{"observer": "robot"}]}, "conditions[0].observer"),
        ({"human_feedback": {"guesses_per_snippet": 0}}, "human_feedback.guesses_per_snippet"),
        ({"practice": [{"path": [[8, 4], [6, 4]], "goal": 0}]}, "practice[0].path[1]"),
        ({"slug": "Bad Slug"}, "slug"),
        ({"episodes": 0}, "episodes"),
    ],
)
def test_invalid_study_configs_get_422_naming_the_field(app_client, change, field):
    response = app_client.post("/api/v1/admin/studies", json=learning_config(**change), headers=ADMIN)
    assert response.status_code == 422
    assert field in response.json()["message"]
    assert app_client.get("/api/v1/admin/studies", headers=ADMIN).json() == []


def test_study_config_schema_is_in_the_openapi_docs(app_client):
    schemas = app_client.get("/openapi.json").json()["components"]["schemas"]
    assert {"LearningStudyConfig", "JudgementStudyConfig", "HumanFeedbackPolicy"} <= set(schemas)
    assert app_client.get("/docs").status_code == 200


def test_duplicate_slug_is_refused(app_client):
    create(app_client, learning_config())
    again = app_client.post("/api/v1/admin/studies", json=learning_config(), headers=ADMIN)
    assert again.status_code == 409 and "slug" in again.json()["message"]


# --------------------------------------------------------------------- join
def test_join_resumes_the_same_attempt_and_never_duplicates(app_client):
    create(app_client, learning_config())
    first = Participant(app_client, "study", pid="P1", session_id="S1")
    again = Participant(app_client, "study", pid="P1", session_id="S1")  # same attempt, second device
    assert again.joined["resumed"] and again.joined["participant_id"] == first.joined["participant_id"]
    with db_of(app_client).transaction() as session:
        assert len(session.scalars(select(Identity)).all()) == 1
    # both devices keep working: the earlier token is not revoked
    assert first.task()["status"] == "task" and again.task()["status"] == "task"
    by_token = app_client.post(
        "/api/v1/studies/study/participants", json={"consent": True, "PROLIFIC_PID": "P1"}, headers=first.headers
    )
    assert by_token.status_code == 200 and by_token.json()["resumed"] is True


def test_declined_consent_stores_only_the_refusal(app_client):
    create(app_client, learning_config())
    response = app_client.post(
        "/api/v1/studies/study/participants", json={"consent": False, "PROLIFIC_PID": "X"}
    )
    assert response.json() == {"status": "declined"}
    with db_of(app_client).transaction() as session:
        assert [(r.refusals) for r in session.scalars(select(RefusalCount))] == [1]  # a count, no row of its own
        assert session.scalars(select(Identity)).all() == []
    assert app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()["refusals"] == 1


def test_quota_exclusive_studies_and_pause(app_client):
    create(app_client, learning_config(slug="a", participant_quota=1, exclusive_group="g"))
    create(app_client, learning_config(slug="b", exclusive_group="g"))
    Participant(app_client, "a", pid="P1")
    full = app_client.post("/api/v1/studies/a/participants", json={"consent": True, "PROLIFIC_PID": "P2"})
    assert full.status_code == 409 and full.json()["error"] == "study_full"
    repeat = app_client.post("/api/v1/studies/b/participants", json={"consent": True, "PROLIFIC_PID": "P1"})
    assert repeat.status_code == 409 and repeat.json()["error"] == "already_participated"
    assert app_client.post("/api/v1/admin/studies/b/pause", headers=ADMIN).json()["status"] == "paused"
    paused = app_client.post("/api/v1/studies/b/participants", json={"consent": True, "PROLIFIC_PID": "P3"})
    assert paused.status_code == 409
    app_client.post("/api/v1/admin/studies/b/resume", headers=ADMIN)
    assert Participant(app_client, "b", pid="P3").joined["status"] == "joined"
    assert app_client.post("/api/v1/studies/nope/participants", json={"consent": True}).status_code == 404


# -------------------------------------------------------------------- tasks
ENV1_GOALS = {(2, 7), (2, 1)}


def test_tasks_reveal_no_target_and_goal_order_is_shuffled(app_client):
    create(
        app_client, learning_config(conditions=[{"observer": "human", "runs": 12}], tasks_per_participant=1)
    )
    orders = set()
    for _ in range(12):
        task = Participant(app_client, "study").task()
        text = json.dumps(task).lower()
        assert "target" not in text and "correct" not in text
        goals = task["task"]["goals"]
        assert sorted(g["index"] for g in goals) == [0, 1]
        orders.add(tuple(tuple(g["cell"]) for g in goals))
        cells = task["task"]["cells"]
        # the run's first readable step: the agent has left the start, and it is not on a goal
        assert cells[0] == [8, 4] and any(c != [8, 4] for c in cells) and tuple(cells[-1]) not in ENV1_GOALS
    assert len(orders) == 2  # both orders occur among 12 participants (fails with probability 2^-11)


def test_response_is_idempotent_and_bad_guesses_write_nothing(app_client):
    create(app_client, learning_config(human_feedback={"judged_episodes": [0], "guesses_per_snippet": 2}))
    alice, bob = Participant(app_client, "study"), Participant(app_client, "study")
    task = alice.task()
    assert alice.answer(task, goal=5).status_code == 422
    assert alice.answer(task, goal=-1).status_code == 422
    stolen = bob.answer(task, goal=0)
    assert stolen.status_code == 403 and stolen.json()["error"] == "not_your_task"
    unknown = alice.answer({"task": {"id": "no-such-task"}}, goal=0)
    assert unknown.status_code == 404
    with db_of(app_client).transaction() as session:
        assert session.scalars(select(Response)).all() == []
    first = alice.answer(task, goal=0, response_id="r" * 16, confidence=6, response_time_ms=812.5,
                         client_shown_at="2026-12-13T10:00:00Z", focus_lost=True)  # fmt: skip
    assert first.status_code == 200 and first.json()["duplicate"] is False
    again = alice.answer(task, goal=0, response_id="r" * 16)
    assert again.status_code == 200 and again.json()["duplicate"] is True
    other = alice.answer(task, goal=1, response_id="s" * 16)
    assert other.status_code == 409  # the task is answered
    with db_of(app_client).transaction() as session:
        responses = session.scalars(select(Response)).all()
        assert len(responses) == 1
        stored = responses[0]
        assert (stored.confidence, stored.response_time_ms, stored.focus_lost) == (6, 812.5, True)
        assert stored.client_shown_at == "2026-12-13T10:00:00Z"
        snippet = session.get(Snippet, stored.snippet_id)
        assert snippet.guesses == 1 and snippet.status == "open"  # needs a second guess


def test_a_participant_never_gets_the_same_snippet_twice_and_oldest_first(app_client):
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 3}],
                                       human_feedback={"judged_episodes": [0], "guesses_per_snippet": 3}))  # fmt: skip
    p = Participant(app_client, "study")
    for _ in range(3):
        task = p.task()
        assert task["status"] == "task"
        assert p.answer(task).status_code == 200
    assert p.task()["status"] == "wait"  # every open snippet was seen by this participant
    with db_of(app_client).transaction() as session:
        answered = [r.snippet_id for r in session.scalars(select(Response).order_by(Response.id))]
    assert len(set(answered)) == 3 and answered == sorted(answered)  # oldest first


def test_abandoned_lease_expires_and_the_snippet_goes_to_the_next_participant(app_client):
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 1}],
                                       human_feedback={"judged_episodes": [0], "lease_seconds": 1.5}))  # fmt: skip
    alice, bob = Participant(app_client, "study"), Participant(app_client, "study")
    task = alice.task()
    assert bob.task()["status"] == "wait"  # the only snippet is leased to alice
    time.sleep(1.6)  # (bob's own lease must outlast two requests on a busy machine)
    bobs = bob.task()
    assert bobs["status"] == "task" and bobs["task"]["cells"] == task["task"]["cells"]
    late = alice.answer(task)
    assert late.status_code == 410 and late.json()["error"] == "task_expired"
    assert bob.answer(bobs).status_code == 200


# ------------------------------------------------------------------ learning
def _drive(client, slug: str, participants: int, answer_target: bool = True) -> list[Participant]:
    people = [Participant(client, slug) for _ in range(participants)]
    for _ in range(500):
        busy = False
        for p in people:
            task = p.task()
            if task["status"] == "task":
                busy = True
                response = p.answer_target(task) if answer_target else p.answer(task, goal=0)
                assert response.status_code in (200, 410), response.text
        if not busy:
            break
    return people


def _replay_matches(client) -> int:
    """Every run's Q-table equals a fresh learner fed the stored feedback; returns runs checked."""
    with db_of(client).transaction() as session:
        runs = session.scalars(select(Run)).all()
        for run in runs:
            rows = session.scalars(
                select(Feedback).where(Feedback.run_id == run.id).order_by(Feedback.seq)
            ).all()
            assert [f.seq for f in rows] == list(range(run.steps_trained))
            state = json.loads(run.state)
            # a simulated run (policy-shaped by default) labels its steps by its own observer
            observer = session.scalar(select(Condition.observer).where(Condition.id == run.condition_id))
            replayed = replay_feedback(state, [f.o_hat for f in rows], guesses=[f.guesses for f in rows],
                                       fallback=make_observer("Q-OBS-P" if observer == "human" else observer))  # fmt: skip
            stored = np.frombuffer(base64.b64decode(state["q"]), dtype="<f8")
            assert np.array_equal(replayed.q.ravel(), stored)
    return len(runs)


def test_guesses_train_the_learners_and_replay_exactly(app_client):
    create(app_client, learning_config(episodes=3, tasks_per_participant=200,
                                       human_feedback={"judged_episodes": [0, 2], "every_steps": 2}))  # fmt: skip
    _drive(app_client, "study", participants=3)
    while run_once(db_of(app_client)):
        pass
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert all(r["status"] == "done" for r in progress["runs"])
    human = [r for r in progress["runs"] if r["observer"] == "human"]
    assert all(r["human_feedback"] > 0 and r["model_feedback"] > 0 for r in human)
    assert all(len(r["learning_curve"]) == 3 for r in progress["runs"])
    share = next(c for c in progress["conditions"] if c["observer"] == "human")["fallback_share"]
    assert 0 < share < 1
    assert _replay_matches(app_client) == 4
    with db_of(app_client).transaction() as session:
        sources = {f.source for f in session.scalars(select(Feedback))}
        # O-hat from people is the share of guesses naming the target: all right here
        human_o = {f.o_hat for f in session.scalars(select(Feedback).where(Feedback.source == "participant"))}
    assert sources == {"participant", "model:Q-OBS-P"}
    assert human_o == {1.0}


def test_identical_prefixes_reuse_earlier_guesses(app_client):
    # Every episode's first step from the start is one of three readable prefixes: the
    # later episodes' first steps must find them judged already.
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 4}], episodes=3,
                                       tasks_per_participant=500,
                                       human_feedback={"judged_episodes": "all", "every_steps": 10}))  # fmt: skip
    _drive(app_client, "study", participants=2, answer_target=False)
    with db_of(app_client).transaction() as session:
        human = session.scalars(select(Feedback).where(Feedback.source == "participant")).all()
        snippets = {s.id: s for s in session.scalars(select(Snippet).where(Snippet.kind == "learning"))}
        reused = [f for f in human if snippets[f.snippet_id].run_id != f.run_id]
        assert reused, "first steps of the second episodes coincide with judged ones"
        for f in reused:
            assert f.o_hat == snippets[f.snippet_id].o_hat
        assert len(human) > len(snippets)
    _replay_matches(app_client)


def test_deadline_falls_back_to_the_model_observer(app_client):
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 1}],
                                       human_feedback={"judged_episodes": [0], "deadline_seconds": 0.2}))  # fmt: skip
    time.sleep(0.3)
    assert expire_deadlines(db_of(app_client)) == 1
    with db_of(app_client).transaction() as session:
        first = session.scalars(select(Feedback).order_by(Feedback.id)).first()
        assert first.source == "model:Q-OBS-P" and first.snippet_id is not None
        assert session.get(Snippet, first.snippet_id).status == "fallback"
    _replay_matches(app_client)


# -------------------------------------------------------------- operations
def test_attention_checks_exclude_and_excluded_guesses_do_not_reach_learners(app_client):
    item = {"path": [[8, 4], [7, 4], [7, 5], [6, 5], [6, 6], [5, 6], [5, 7], [4, 7], [3, 7]], "goal": 0}
    attention = {"items": [item, item, item], "every": 1, "max_failures": 2}
    create(app_client, learning_config(attention_checks=attention, tasks_per_participant=10,
                                       conditions=[{"observer": "human", "runs": 1}],
                                       human_feedback={"judged_episodes": [0, 1]}))  # fmt: skip
    p = Participant(app_client, "study")
    kinds = []
    for _ in range(6):
        task = p.task()
        kinds.append(stored_kind(app_client, task))
        if kinds[-1] == "attention":
            wrong = 1 - p.shown_index_of(task, [2, 7])
            assert p.answer(task, goal=wrong).status_code == 200
        else:
            assert p.answer_target(task).status_code == 200
    assert kinds[:4] == ["learning", "attention", "learning", "attention"]
    with db_of(app_client).transaction() as session:
        responses = session.scalars(select(Response).order_by(Response.id)).all()
        learning = [r for r in responses if r.kind == "learning"]
        assert [r.counted for r in learning] == [True, True, False, False][: len(learning)]
        assert session.scalars(select(Feedback).where(Feedback.source == "participant")).all().__len__() == 2
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert progress["participants"] == {"excluded": 1}


def test_practice_comes_first_with_feedback_and_never_reaches_learners(app_client):
    practice = [
        {"path": [[8, 4], [8, 3], [8, 2], [7, 2]], "goal": 1},
        {"path": [[8, 4], [8, 3], [7, 3]], "goal": 1},
    ]
    create(app_client, learning_config(practice=practice))
    p = Participant(app_client, "study")
    for item in practice:
        task = p.task()
        assert task["task"]["kind"] == "practice" and task["task"]["cells"] == item["path"]
        ack = p.answer(task, goal=0).json()
        assert ack["answer"] == p.shown_index_of(task, [[2, 7], [2, 1]][item["goal"]])
        assert ack["correct"] == (ack["answer"] == 0)
    assert p.task()["task"]["kind"] == "learning"
    with db_of(app_client).transaction() as session:
        assert all(not r.counted for r in session.scalars(select(Response)))
        assert session.scalars(select(Feedback).where(Feedback.source == "participant")).all() == []


def test_completion_needs_every_task_and_the_questionnaire(app_client):
    questions = [
        {"id": "age", "text": "Age?", "kind": "text"},
        {"id": "ease", "text": "Ease", "kind": "likert"},
    ]
    create(app_client, learning_config(tasks_per_participant=2, questionnaire=questions,
                                       completion_url="https://example.org/done?cc={code}"))  # fmt: skip
    p = Participant(app_client, "study")
    for _ in range(2):
        state = p.task()
        assert state["status"] == "task" and "completion_code" not in json.dumps(state)
        p.answer_target(state)
    state = p.task()
    assert state["status"] == "questionnaire" and [q["id"] for q in state["questions"]] == ["age", "ease"]
    bad = app_client.post(
        "/api/v1/participant/questionnaire", json={"answers": {"age": "31", "ease": "9"}}, headers=p.headers
    )
    assert bad.status_code == 422 and "ease" in bad.json()["message"]
    missing = app_client.post(
        "/api/v1/participant/questionnaire", json={"answers": {"ease": "3"}}, headers=p.headers
    )
    assert missing.status_code == 422 and "age" in missing.json()["message"]
    ok = app_client.post(
        "/api/v1/participant/questionnaire", json={"answers": {"age": "31", "ease": "3"}}, headers=p.headers
    )
    assert ok.status_code == 200
    done = p.task()
    study = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert done["status"] == "done" and done["completion_code"] == study["completion_code"]
    assert done["redirect_url"] == f"https://example.org/done?cc={study['completion_code']}"
    assert done["receipt"]
    payments = app_client.get("/api/v1/admin/studies/study/payments", headers=ADMIN).text
    assert done["receipt"] in payments and p.pid in payments


def test_privacy_export_has_no_identities_and_pilot_is_left_out(app_client):
    create(app_client, learning_config(slug="pilot", pilot=True))
    p = Participant(app_client, "pilot", pid="SECRET-PID-1")
    p.answer_target(p.task())
    data = app_client.get("/api/v1/admin/studies/pilot/export", headers=ADMIN)
    archive = zipfile.ZipFile(io.BytesIO(data.content))
    assert {"responses.csv", "participants.csv", "feedback.csv", "runs.csv", "study.json"} <= set(
        archive.namelist()
    )
    everything = b"".join(archive.read(n) for n in archive.namelist())
    assert b"SECRET-PID-1" not in everything
    assert archive.read("responses.csv").decode().count("\n") == 1  # header only: pilot left out
    with_pilot = app_client.get(
        "/api/v1/admin/studies/pilot/export?format=json&include_pilot=true", headers=ADMIN
    ).json()
    assert len(with_pilot["responses"]) == 1 and with_pilot["responses"][0]["pilot"] is True
    assert "SECRET-PID-1" not in json.dumps(with_pilot)
    assert (
        "SECRET-PID-1"
        in app_client.get("/api/v1/admin/studies/pilot/payments?include_pilot=true", headers=ADMIN).text
    )
    with db_of(app_client).transaction() as session:  # no IP address or user agent anywhere
        for table in ("responses", "participants", "identities", "assignments"):
            rows = session.execute(text(f"SELECT * FROM {table}")).all()
            assert "testclient" not in repr(rows) and "127.0.0.1" not in repr(rows)


def test_withdrawal_deletes_answers_and_flags_the_runs_that_used_them(app_client):
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 1}]))
    p = Participant(app_client, "study")
    for _ in range(2):
        p.answer_target(p.task())
    response = app_client.post("/api/v1/participant/withdraw", headers=p.headers)
    assert response.json() == {"status": "withdrawn", "deleted_responses": 2}
    with db_of(app_client).transaction() as session:
        assert session.scalars(select(Response)).all() == []
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert progress["runs"][0]["withdrawn_updates"] == 2 and progress["participants"] == {"withdrawn": 1}
    export = app_client.get("/api/v1/admin/studies/study/export?format=json", headers=ADMIN).json()
    assert export["runs"][0]["withdrawn_updates"] == 2
    after = app_client.get("/api/v1/participant/task", headers=p.headers)
    assert after.status_code == 410 and after.json()["error"] == "withdrawn"
    q = Participant(app_client, "study")
    q.answer_target(q.task())
    admin = app_client.post(
        f"/api/v1/admin/studies/study/participants/{q.joined['participant_id']}/withdraw", headers=ADMIN
    )
    assert admin.json()["deleted_responses"] == 1


# ---------------------------------------------------------------- judgement
def test_judgement_study_from_a_learning_study(app_client):
    create(app_client, learning_config(slug="source", conditions=[{"observer": "Q-OBS-P", "runs": 3},
                                                                  {"observer": "Q-L", "runs": 3}], episodes=40))  # fmt: skip
    too_early = app_client.post("/api/v1/admin/studies", headers=ADMIN, json={
        "kind": "judgement", "slug": "judge", "from_study": {"study": "source", "best": 1, "worst": 1}})  # fmt: skip
    assert too_early.status_code == 422 and "from_study" in too_early.json()["message"]
    while run_once(db_of(app_client)):
        pass
    create(app_client, {"kind": "judgement", "slug": "judge", "from_study": {"study": "source", "best": 1, "worst": 1},
                        "prefix_fractions": [0.3, 0.6], "tasks_per_participant": 10})  # fmt: skip
    p = Participant(app_client, "judge")
    labels = []
    while (task := p.task())["status"] == "task":
        assert task["task"]["kind"] == "judgement"
        with db_of(app_client).transaction() as session:
            labels.append(session.scalar(select(Snippet.label).join(Assignment, Assignment.snippet_id == Snippet.id)
                                         .where(Assignment.public_id == task["task"]["id"])))  # fmt: skip
        assert p.answer_target(task).status_code == 200
    assert task["status"] == "done"
    assert len(labels) == len(set(labels)) and 2 <= len(labels) <= 4  # each trajectory once, at one length


def test_stop_mode_hides_the_goal_cell_and_records_the_stop(app_client):
    path = [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]]
    create(app_client, {"kind": "judgement", "slug": "stop", "mode": "stop", "trajectories": [{"path": path}],
                        "tasks_per_participant": 1})  # fmt: skip
    p = Participant(app_client, "stop")
    task = p.task()
    assert task["task"]["mode"] == "stop" and task["task"]["cells"] == path[:-1]
    assert (
        p.answer(task, goal=p.shown_index_of(task, [2, 7]), stop_step=4, stop_time_ms=2100.0).status_code
        == 200
    )
    with db_of(app_client).transaction() as session:
        response = session.scalars(select(Response)).one()
        assert response.correct and (response.stop_step, response.stop_time_ms) == (4, 2100.0)


def test_every_step_snippets_are_readable_and_the_rest_fall_back(app_client):
    # judged at every step, but people see only short prefixes where the agent has left the
    # start and that do not end on a goal; the fallback observer answers the other steps
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 3}], episodes=2,
                                       tasks_per_participant=500,
                                       human_feedback={"judged_episodes": "all", "max_snippet_cells": 6}))  # fmt: skip
    _drive(app_client, "study", participants=2)
    with db_of(app_client).transaction() as session:
        shown = session.scalars(select(Snippet).where(Snippet.kind == "learning")).all()
        feedback = session.scalars(select(Feedback).order_by(Feedback.run_id, Feedback.seq)).all()
    assert shown
    for s in shown:
        assert 2 <= len(s.cells) <= 6 and any(c != [8, 4] for c in s.cells) and tuple(s.cells[-1]) not in ENV1_GOALS
    people = [f for f in feedback if f.source == "participant"]
    assert people and all(f.step <= 5 for f in people)
    model = [f for f in feedback if f.source == "model:Q-OBS-P"]
    assert any(f.step > 5 for f in model)  # the long prefixes fell back
    _replay_matches(app_client)


def test_progress_counts_the_screens_a_participant_is_actually_shown(app_client):
    # one trajectory (a person judges one prefix of it), though tasks_per_participant says 6:
    # the totals say 1 task and 1 practice screen
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]
    create(app_client, {"kind": "judgement", "slug": "few", "environment": "env1", "tasks_per_participant": 6,
                        "trajectories": [{"path": path}], "prefix_fractions": [0.25, 0.5],
                        "practice": [{"path": [[8, 4], [8, 3], [8, 2], [7, 2]], "goal": 1}]})  # fmt: skip
    person = Participant(app_client, "few")
    seen = []
    while (task := person.task())["status"] == "task":
        seen.append((task["progress"]["screens_done"], task["progress"]["screens_total"]))
        assert person.answer(task, goal=0).status_code == 200
    assert seen == [(0, 2), (1, 2)]
    assert task["status"] in ("done", "questionnaire")
    assert (task["progress"]["screens_done"], task["progress"]["screens_total"]) == (2, 2)
