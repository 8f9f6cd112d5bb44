"""A learned-strategy condition over HTTP: rounds of queries, model versions, exact replay."""

from __future__ import annotations

import base64
import itertools
import json

import numpy as np
from sqlalchemy import func, select

from legibility.environment import get_preset
from legibility.human_model import boltzmann_table
from legibility.planning import MIN_GUESSES_TO_FIT
from server.models import Assignment, ModelVersion, Response, Run, Snippet
from server.models import Participant as ParticipantRow
from server.runs.learned import replay_condition
from server.runs.worker import run_once
from server.studies.configs_schema import LearningStudyConfig
from tests.factories import ADMIN, Participant, create

ENV = get_preset("env1")
#: The simulated people: the method's goal inference with rationality 1.5 and lapse 0.05.
PEOPLE = boltzmann_table(ENV, 1.5, 0.05)


def learned_config(**human_feedback) -> dict:
    return {
        "kind": "learning", "slug": "learned", "environment": "env1", "episodes": 40, "seed": 3,
        "parameters": {"shaping": "cost"},
        "conditions": [
            {"observer": "human", "runs": 5, "strategy": "learned", "guess_budget": 24},
            {"observer": "Q-OBS-P", "runs": 5},
        ],
        "human_feedback": {"round_guesses": 12, "guesses_per_query": 3, "max_snippet_cells": 12, **human_feedback},
        "tasks_per_participant": 30,
    }  # fmt: skip


def db_of(client):
    return client.app.state.db


def answer_like_people(participant: Participant, task: dict, rng: np.random.Generator):
    """Choose a goal as the simulated population would, from the cell the snippet reached."""
    cell = ENV.index(tuple(task["task"]["cells"][-1]))
    goal = int(rng.choice(ENV.n_goals, p=PEOPLE[cell]))
    shown = participant.shown_index_of(task, list(ENV.goals[goal]))
    response = participant.answer(task, goal=shown)
    assert response.status_code == 200, response.text


def drive(
    client, *, participants: int | list[Participant], seed: int = 0, max_wait_streak: int | None = None
) -> int:
    """Participants (these, or this many new ones) answer whatever they are given, the worker runs
    between answers; returns answers. With ``max_wait_streak``, nobody waits more times in a row."""
    rng = np.random.default_rng(seed)
    people = participants if isinstance(participants, list) else [
        Participant(client, "learned") for _ in range(participants)
    ]  # fmt: skip
    participants = len(people)
    streaks = [0] * participants
    answers = 0
    for _ in range(200):
        run_once(db_of(client))
        busy = False
        for i, p in enumerate(people):
            task = p.task()
            streaks[i] = streaks[i] + 1 if task["status"] == "wait" else 0
            assert max_wait_streak is None or streaks[i] <= max_wait_streak, f"participant {i} waits"
            if task["status"] == "task":
                answer_like_people(p, task, rng)
                answers += 1
                busy = True
        if not busy and all(p.task()["status"] == "done" for p in people):
            # nothing is left for anyone to answer; the worker fits the last version
            while run_once(db_of(client)):
                pass
            return answers
    raise AssertionError("the study did not finish")


def test_a_learned_condition_spends_its_budget_in_rounds_and_replays_exactly(app_client):
    create(app_client, learned_config())
    # before the first round the participants wait (never longer than the retry hint)
    early = Participant(app_client, "learned").task()
    assert early["status"] == "wait" and early["retry_after"] <= 2
    answers = drive(app_client, participants=4)
    assert answers == 24  # the budget exactly, nothing more asked
    with db_of(app_client).transaction() as session:
        versions = session.scalars(select(ModelVersion).order_by(ModelVersion.version)).all()
        queries = session.scalars(select(Snippet).where(Snippet.condition_id.is_not(None))).all()
        runs = session.scalars(select(Run).where(Run.condition_id == versions[0].condition_id).order_by(Run.index)).all()
        rows = [
            {c.name: getattr(v, c.name) for c in ModelVersion.__table__.columns} for v in versions
        ]
        states = [json.loads(r.state) for r in runs]
        statuses = {r.status for r in runs}
        query_rows = [(q.cells, q.guesses, q.guesses_needed, q.query_score, q.chosen_by_version_id, q.run_id)
                      for q in queries]  # fmt: skip
    # version 0 is the fallback; every later one refits on all guesses so far (the fallback
    # again below MIN_GUESSES_TO_FIT); the last on all 24
    assert rows[0]["family"] == "fallback:Q-OBS-P" and rows[0]["n_guesses"] == 0
    assert all(r["family"].startswith("fallback") == (r["n_guesses"] < MIN_GUESSES_TO_FIT) for r in rows)
    counts = [r["n_guesses"] for r in rows]
    # a refit once half a round (6) of new guesses is in, the last one on all 24
    assert counts[0] == 0 and counts[-1] == 24 and len(counts) >= 3
    assert all(d >= 6 for d in np.diff(counts[:-1]))
    assert counts == sorted(set(counts))
    assert rows[-1]["family"] in ("boltzmann", "logit") and rows[-1]["held_out"]
    assert statuses == {"done"}
    # the queries: prefixes a learner took, short, moving, never ending on a goal, 3 people each
    assert sum(g for _, g, _, _, _, _ in query_rows) == 24
    for cells, guesses, needed, score, chosen_by, run_id in query_rows:
        assert run_id is None and chosen_by is not None and score > 0
        assert guesses == needed <= 3
        assert 2 <= len(cells) <= 12 and tuple(cells[-1]) not in ENV.goals
        assert cells[0] == list(ENV.start) and cells[-1] != cells[0] and cells[-1] != cells[-2]
        for a, b in itertools.pairwise(cells):
            assert ENV.is_legal_step(tuple(a), tuple(b))
    # replay: refit every version from its stored guesses; the last retrains every run bit for bit
    config = LearningStudyConfig.model_validate(learned_config())
    condition = config.conditions[0]
    for row in rows:
        model, trained = replay_condition(env=ENV, config=config, condition=condition, version=row)
        if model is not None:
            assert model.parameters == row["parameters"]
            table = model.target_table(ENV)
            assert [None if np.isnan(v) else v for v in table.tolist()] == row["target_table"]
    for state, q in zip(states, trained.q, strict=True):
        stored = np.frombuffer(base64.b64decode(state["q"]), dtype="<f8")
        assert np.array_equal(stored, q.ravel())


def test_progress_and_export_show_the_model_versions(app_client):
    create(app_client, learned_config())
    drive(app_client, participants=3, seed=1)
    progress = app_client.get("/api/v1/admin/studies/learned", headers=ADMIN).json()
    learned = next(c for c in progress["conditions"] if c["observer"] == "human")
    assert learned["strategy"] == "learned"
    assert learned["guess_budget"] == 24 and learned["guesses_spent"] == 24
    counts = [v["n_guesses"] for v in learned["model_versions"]]
    assert counts[0] == 0 and counts[-1] == 24 and counts == sorted(set(counts))
    exported = app_client.get("/api/v1/admin/studies/learned/export?format=json", headers=ADMIN).json()
    versions = exported["model_versions"]
    assert [v["version"] for v in versions] == list(range(len(counts)))
    # every learned run names the version it was trained on: the last, fitted on all guesses
    human_runs = [r for r in exported["runs"] if r["observer"] == "human"]
    assert {r["model_version"] for r in human_runs} == {len(counts) - 1}
    assert {r["model_version"] for r in exported["runs"] if r["observer"] != "human"} == {None}
    scored = [s for s in exported["snippets"] if s["query_score"] is not None]
    assert {s["chosen_by_version"] for s in scored} <= set(range(len(counts) - 1))
    assert scored and len(scored) == len([s for s in exported["snippets"] if s["condition"] == "human"])


def test_learned_config_is_checked(app_client):
    bad = learned_config()
    bad["conditions"][0].pop("guess_budget")
    response = app_client.post("/api/v1/admin/studies", json=bad, headers=ADMIN)
    assert response.status_code == 422 and "guess_budget" in response.text
    bad = learned_config(fallback_observer="Q-OBS-L")
    response = app_client.post("/api/v1/admin/studies", json=bad, headers=ADMIN)
    assert response.status_code == 422 and "Q-OBS-L" in response.text
    bad = learned_config()
    bad["conditions"][0]["strategy"] = "every-step"  # a budget the condition would never use
    response = app_client.post("/api/v1/admin/studies", json=bad, headers=ADMIN)
    assert response.status_code == 422 and "conditions[0].guess_budget: only the learned" in response.text
    bad = learned_config()
    bad["conditions"][1]["strategy"] = "learned"
    response = app_client.post("/api/v1/admin/studies", json=bad, headers=ADMIN)
    assert response.status_code == 422 and "conditions[1].strategy" in response.text


def test_queries_that_expire_unanswered_are_asked_again_under_the_same_version(app_client):
    import time

    from server.runs.worker import expire_deadlines

    create(app_client, learned_config(deadline_seconds=0.2))
    db = db_of(app_client)
    run_once(db)
    for _ in range(3):  # nobody answers: each time the queries fall back and are asked again
        time.sleep(0.3)
        assert expire_deadlines(db) > 0
        run_once(db)
    with db.transaction() as session:
        versions = session.scalars(select(ModelVersion)).all()
        queries = session.scalars(select(Snippet).where(Snippet.condition_id.is_not(None))).all()
    assert len(versions) == 1  # no new model version without new guesses
    assert {q.chosen_by_version_id for q in queries} == {versions[0].id}
    assert sum(q.status == "open" for q in queries) > 0 and sum(q.status == "fallback" for q in queries) > 0
    # and the study goes on once people come
    assert drive(app_client, participants=4) == 24


def test_fewer_people_than_a_query_asks_for_never_wait(app_client):
    """3 people and 10 guesses per query: each query would wait for people who never come.
    Someone with nothing left to answer is asked the best prefix they have not seen, for one
    guess, paid by an open query they answered already: nobody waits twice in a row, and the
    budget is spent exactly, every query then holding the guesses it asked for."""
    create(app_client, learned_config(guesses_per_query=10, round_guesses=20))
    assert drive(app_client, participants=3, max_wait_streak=1) == 24
    with db_of(app_client).transaction() as session:
        queries = session.scalars(select(Snippet).where(Snippet.condition_id.is_not(None))).all()
        statuses = set(session.scalars(select(Run.status).where(Run.condition_id == queries[0].condition_id)))
        answered = [
            {tuple(c[-1]) for c, in session.execute(
                select(Snippet.cells).join(Assignment, Assignment.snippet_id == Snippet.id)
                .where(Assignment.participant_id == pid, Snippet.condition_id.is_not(None)))}
            for pid in session.scalars(select(ParticipantRow.id))
        ]  # fmt: skip
        per_person = [
            session.scalar(select(func.count()).select_from(Assignment).join(Snippet).where(
                Assignment.participant_id == pid, Snippet.condition_id.is_not(None)))
            for pid in session.scalars(select(ParticipantRow.id))
        ]  # fmt: skip
    assert sum(q.guesses for q in queries) == 24 and statuses == {"done"}
    assert all(q.guesses == q.guesses_needed for q in queries)
    assert any(q.guesses_needed == 1 for q in queries)  # asked of one person who had nothing else
    assert all(q.guesses_needed < 10 for q in queries if q.guesses_needed != 1)  # gave guesses up
    # nobody is asked twice about the same prefix end
    assert [len(a) for a in answered] == per_person


def test_a_withdrawal_flags_every_version_and_learned_run_fitted_to_its_guesses(app_client):
    create(app_client, learned_config())
    people = [Participant(app_client, "learned") for _ in range(4)]
    assert drive(app_client, participants=people, seed=4) == 24
    leaver = people[0]
    with db_of(app_client).transaction() as session:
        theirs = set(session.scalars(
            select(Response.id).join(ParticipantRow, ParticipantRow.id == Response.participant_id)
            .where(ParticipantRow.public_id == leaver.joined["participant_id"], Response.counted.is_(True))))
        fitted = {v.version: len(theirs & set(v.response_ids)) for v in session.scalars(select(ModelVersion))}
    assert theirs and max(fitted.values()) > 0
    assert app_client.post("/api/v1/participant/withdraw", headers=leaver.headers).status_code == 200
    progress = app_client.get("/api/v1/admin/studies/learned", headers=ADMIN).json()
    learned = next(c for c in progress["conditions"] if c["observer"] == "human")
    # every version keeps its anonymous guesses (it still replays) and counts the withdrawn ones
    assert {v["version"]: v["withdrawn_guesses"] for v in learned["model_versions"]} == fitted
    # the runs were trained on the last version: each shows its withdrawn guesses
    last = max(fitted)
    human_runs = [r for r in progress["runs"] if r["observer"] == "human"]
    assert {r["withdrawn_updates"] for r in human_runs} == {fitted[last]}
    assert {r["withdrawn_updates"] for r in progress["runs"] if r["observer"] != "human"} == {0}
    exported = app_client.get("/api/v1/admin/studies/learned/export?format=json", headers=ADMIN).json()
    assert {r["withdrawn_updates"] for r in exported["runs"] if r["observer"] == "human"} == {fitted[last]}
    # a closed query keeps the withdrawn guess in its count: the budget does not give it back
    assert learned["guesses_spent"] == 24 and learned["guesses_received"] == 24 - fitted[last]


def test_potential_shaping_trains_learned_runs_on_the_model_and_replays(app_client):
    """Potential shaping needs O-hat as a function of the cell: the learned model is one, people's
    per-step guesses are not (refused by name)."""
    per_step = learned_config()
    per_step["parameters"] = {"shaping": "potential"}
    per_step["conditions"][0] = {"observer": "human", "runs": 2}
    refused = app_client.post("/api/v1/admin/studies", json=per_step, headers=ADMIN)
    assert refused.status_code == 422 and "parameters.shaping: 'potential'" in refused.text
    assert "step by step" in refused.text
    config = learned_config()
    config["parameters"] = {"shaping": "potential"}
    create(app_client, config)
    assert drive(app_client, participants=3, seed=5) == 24
    with db_of(app_client).transaction() as session:
        last = session.scalars(select(ModelVersion).order_by(ModelVersion.version.desc()).limit(1)).one()
        row = {c.name: getattr(last, c.name) for c in ModelVersion.__table__.columns}
        runs = session.scalars(select(Run).where(Run.condition_id == last.condition_id).order_by(Run.index)).all()
        states = [json.loads(r.state) for r in runs]
    parsed = LearningStudyConfig.model_validate(config)
    _, trained = replay_condition(env=ENV, config=parsed, condition=parsed.conditions[0], version=row)
    for state, q in zip(states, trained.q, strict=True):
        assert np.array_equal(np.frombuffer(base64.b64decode(state["q"]), dtype="<f8"), q.ravel())
    # and the shaping is really potential: the same version under the cost form trains other tables
    cost = LearningStudyConfig.model_validate(learned_config())
    _, other = replay_condition(env=ENV, config=cost, condition=cost.conditions[0], version=row)
    assert not np.array_equal(other.q, trained.q)
