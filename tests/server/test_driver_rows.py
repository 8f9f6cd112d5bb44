"""What the learning loop writes by hand is what the ORM and the definitions write: the feedback
and episode rows it inserts as positional tuples (server.runs.service StepRows, server.driver
InsertRows) are stored exactly as the ORM stores the same values (the same text, numbers and
types in every column, on SQLite and on PostgreSQL), and a snippet's prefix key and cells
written from its indices are those of its cells."""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime, timedelta, timezone
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select, text

from legibility.environment import PRESETS, Environment
from legibility.learner import GreedyRollout, StepLearner
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from server.db import Database
from server.driver import Driver, InsertRows, Sql
from server.models import Episode, Feedback, Run, utcnow
from server.runs.service import _INSERT_SNIPPET, StepRows, cells_json, prefix_key, prefix_key_of_indices
from server.studies.configs_schema import LearningStudyConfig
from server.studies.service import create_study
from tests.factories import WALLED_GRID, learning_config

MOMENT = datetime(2026, 12, 15, 6, 1, 2, 7, tzinfo=UTC)
CELLS = [(8, 4), (7, 4), (7, 5)]
GREEDY = [
    GreedyRollout(cells=[(8, 4), (7, 4), (6, 4)], reached=True, legibility=0.1 + 0.2),
    GreedyRollout(cells=[(8, 4), (8, 4)], reached=False, legibility=None),
]
#: (seq, episode, step, o_hat, source, snippet_id, guesses): floats that print long, an int-valued
#: O-hat, no snippet and a snippet.
FEEDBACK = [
    (0, 0, 1, 0.1 + 0.2, "model:Q-OBS-P", None, 0),
    (1, 0, 2, 1.0, "participant", "snippet", 3),
    (2, 0, 3, 0.0, "model:Q-OBS-P", None, 0),
    (3, 1, 1, 2.0 / 3.0, "participant", "snippet", 1),
    # more than one statement's batch of rows (InsertRows.batch), and a remainder
    *[(seq, 2, seq - 3, seq / 7, "model:Q-OBS-L", None, 0) for seq in range(4, 74)],
]


def _columns(model: type[Any]) -> list[str]:
    return [c.name for c in model.__table__.columns if c.name not in ("id", "run_id")]  # type: ignore[attr-defined]


def _stored(session: Any, *, table: str, run_id: int, columns: list[str], postgres: bool) -> list[tuple[Any, ...]]:
    """Each row's columns as the database holds them: on SQLite the value and its storage class,
    on PostgreSQL its text form."""
    shown = ", ".join(f"{c}::text" if postgres else f"{c}, typeof({c})" for c in columns)
    order = "seq" if table == "feedback" else "episode"
    query = text(f"SELECT {shown} FROM {table} WHERE run_id = :run_id ORDER BY {order}")
    return [tuple(row) for row in session.execute(query, {"run_id": run_id}).all()]


def test_step_rows_are_stored_as_the_orm_stores_the_same_values(database_url):
    db = Database(database_url)
    try:
        with db.transaction() as session:
            create_study(session, config=LearningStudyConfig.model_validate(learning_config()), now=utcnow())
        with db.transaction() as session:
            # the simulated runs: nothing trained them yet (the human ones published a snippet)
            by_hand, by_orm = session.scalars(select(Run.id).where(Run.status == "running").order_by(Run.id)).all()
            snippet_id = session.execute(text("SELECT min(id) FROM snippets")).scalar_one()
            rows = StepRows()
            for seq, episode, step, o_hat, source, snippet, guesses in FEEDBACK:
                rows.step(by_hand, seq=seq, episode=episode, step=step, o_hat=o_hat, source=source,
                          snippet_id=snippet_id if snippet else None, guesses=guesses)  # fmt: skip
                session.add(Feedback(run_id=by_orm, seq=seq, episode=episode, step=step, o_hat=o_hat, source=source,
                                     snippet_id=snippet_id if snippet else None, guesses=guesses))  # fmt: skip
            for episode, greedy in enumerate(GREEDY):
                rows.episode(by_hand, episode=episode, cells=CELLS, terminated=episode == 0, greedy=greedy)
                session.add(Episode(
                    run_id=by_orm, episode=episode, trajectory=[list(c) for c in CELLS], length=len(CELLS) - 1,
                    terminated=episode == 0, greedy_trajectory=[list(c) for c in greedy.cells],
                    greedy_reached=greedy.reached, greedy_legibility=greedy.legibility, finished_at=MOMENT,
                ))  # fmt: skip
            # the moment the rows were made is the one thing that differs: the same for both
            rows.episodes = [(*row[:-1], MOMENT) for row in rows.episodes]
            rows.insert(Driver.of(session))
            session.flush()
        postgres = db.engine.dialect.name == "postgresql"
        with db.read() as session:
            for table, model in (("feedback", Feedback), ("episodes", Episode)):
                columns = _columns(model)
                hand = _stored(session, table=table, run_id=by_hand, columns=columns, postgres=postgres)
                orm = _stored(session, table=table, run_id=by_orm, columns=columns, postgres=postgres)
                assert len(hand) == len(FEEDBACK if table == "feedback" else GREEDY)
                assert hand == orm
            episodes = session.scalars(select(Episode).where(Episode.run_id == by_hand).order_by(Episode.episode))
            first = next(iter(episodes))
            finished = first.finished_at if first.finished_at.tzinfo else first.finished_at.replace(tzinfo=UTC)
            assert (first.trajectory, first.greedy_legibility, finished) == ([list(c) for c in CELLS], 0.1 + 0.2, MOMENT)
    finally:
        db.dispose()


def test_a_positional_statement_takes_question_marks_only():
    insert = InsertRows("feedback", ("run_id", "seq"), fixed={"withdrawn_guesses": "0"})
    assert insert.statement(1).sqlite == "INSERT INTO feedback (run_id, seq, withdrawn_guesses) VALUES (?, ?, 0)"
    assert insert.statement(2).postgres == (
        "INSERT INTO feedback (run_id, seq, withdrawn_guesses) VALUES (%s, %s, 0), (%s, %s, 0)")  # fmt: skip
    assert insert.statement(2) is insert.statement(2)
    with pytest.raises(ValueError, match="33 rows, expected 1 to 32"):
        insert.statement(33)
    with pytest.raises(ValueError, match="not :name parameters"):
        Sql("INSERT INTO t (a) VALUES (:a)", positional=True)
    with pytest.raises(ValueError, match="positional=True"):
        Sql("INSERT INTO t (a) VALUES (?)")


def _key_as_written_before(env: Environment, cells: list[tuple[int, int]]) -> str:
    """The prefix key's definition, spelt out: SHA-256 of [env, cells] as sorted, compact JSON."""
    text = json.dumps([env.to_dict(), [list(c) for c in cells]], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@pytest.mark.parametrize("env", [PRESETS["env1"], PRESETS["env5"], Environment.from_dict(WALLED_GRID)],
                         ids=lambda e: e.name)  # fmt: skip
def test_a_snippets_key_and_cells_are_written_from_its_indices_as_from_its_cells(env):
    """Earlier guesses are found again by key: the key of a learner's indices is the key of the
    same cells (the judgement and learned studies' way), and both are the definition's."""
    rng = np.random.default_rng(env.n_cells)
    for length in [1, 2, 3, 20, 200]:
        indices = tuple(int(i) for i in rng.integers(env.n_cells, size=length))
        cells = [env.cell(i) for i in indices]
        assert prefix_key_of_indices(env, indices) == prefix_key(env, cells) == _key_as_written_before(env, cells)
        assert cells_json(env, indices) == json.dumps([list(c) for c in cells])
    assert prefix_key(env, [env.start]) != prefix_key(PRESETS["env2"], [env.start])


def test_a_moment_bound_again_is_the_same_text_and_a_new_one_its_own():
    """Driver.time keeps the last moment's SQLite text: a unit binds its ``now`` several times."""
    driver = Driver(connection=None, postgres=False)
    plus_two = timezone(timedelta(hours=2))
    moments = [MOMENT, MOMENT, MOMENT.astimezone(plus_two), MOMENT + timedelta(microseconds=1), MOMENT,
               datetime(2026, 12, 15, 8, 1, 2, 7, tzinfo=plus_two)]  # fmt: skip
    texts = [driver.time(m) for m in moments]
    assert texts == [
        "2026-12-15 06:01:02.000007", "2026-12-15 06:01:02.000007", "2026-12-15 06:01:02.000007",
        "2026-12-15 06:01:02.000008", "2026-12-15 06:01:02.000007", "2026-12-15 06:01:02.000007",
    ]  # fmt: skip
    assert driver.time(None) is None and Driver(connection=None, postgres=True).time(MOMENT) is MOMENT


def test_the_rows_of_model_answered_steps_are_those_of_their_values():
    """StepRows.add builds a run's rows straight from the learner's records: the same tuples as
    one row at a time from the records' values (the episode's cells as (row, col))."""
    env = Environment.from_dict(WALLED_GRID)
    learner = StepLearner(env, seed=3, run=1, episodes=4, params=LearningParameters(max_steps=25))
    records = learner.advance_with_model(make_observer("Q-OBS-L"))
    fast, slow = StepRows(), StepRows()
    fast.add(7, records, source="model:Q-OBS-L", env=env)
    for record in records:
        slow.step(7, seq=record.seq, episode=record.episode, step=record.step, o_hat=record.o_hat,
                  source="model:Q-OBS-L")  # fmt: skip
        if record.end is not None:
            slow.episode(7, episode=record.episode, cells=[env.cell(c) for c in record.end.trajectory],
                         terminated=record.end.terminated, greedy=record.end.greedy)  # fmt: skip
    assert len(fast.episodes) == 4 and len(fast.feedback) == len(records) > 40
    assert fast.feedback == slow.feedback
    assert [row[:-1] for row in fast.episodes] == [row[:-1] for row in slow.episodes]
    assert all(type(v) in (int, float, str, bool, type(None)) for row in fast.feedback for v in row)


def test_a_published_snippets_id_is_the_row_it_inserted(database_url):
    """_publish reads the new snippet's id as SQLite's lastrowid (PostgreSQL: RETURNING id)."""
    assert _INSERT_SNIPPET.postgres.endswith(") RETURNING id") and "RETURNING" not in _INSERT_SNIPPET.sqlite
    db = Database(database_url)
    try:
        with db.transaction() as session:
            create_study(session, config=LearningStudyConfig.model_validate(learning_config()), now=utcnow())
        with db.transaction() as session:
            driver = Driver.of(session)
            before = session.execute(text("SELECT max(id) FROM snippets")).scalar_one()
            made = []
            for n in range(3):
                key = f"{n:064d}"
                made.append((key, driver.insert_id(_INSERT_SNIPPET, {
                    "study_id": 1, "run_id": 1, "episode": 0, "step": n + 1, "cells": "[[8, 4], [7, 4]]",
                    "prefix_key": key, "target_goal": 0, "guesses_needed": 1, "created_at": driver.time(MOMENT),
                    "deadline_at": None,
                })))  # fmt: skip
            for key, snippet_id in made:
                found = session.execute(text("SELECT id FROM snippets WHERE prefix_key = :k"), {"k": key}).scalar_one()
                assert found == snippet_id > before
            assert len({i for _, i in made}) == 3
    finally:
        db.dispose()
