"""The participant loop's statements find their rows by index (SQLite's plans, on the migrated
schema): a full scan there grows with the study, and a table read per lease counted grows with
the load (issue 13)."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.dialects import sqlite

from server.migrate import upgrade
from server.models import Response, Run
from server.participants import answers, identity, tasks
from server.runs import service
from server.runs.worker import overdue_snippets


def _plan(path: Path, statement: str) -> list[str]:
    params = {"study_id": 1, "participant_id": 1, "now": "2026-01-01 00:00:00.000000", "token_hash": "x",
              "public_id": "t", "response_id": "r", "prefix_key": "k", "run_id": 1, "episode": 0, "step": 1,
              "cells": "[]", "target_goal": 0, "guesses_needed": 1, "created_at": "c", "deadline_at": None}
    with sqlite3.connect(path) as connection:
        rows = connection.execute(f"EXPLAIN QUERY PLAN {statement}", params).fetchall()
    return [row[3] for row in rows]


def test_the_participant_loops_lookups_use_indexes_and_count_leases_from_one(tmp_path: Path):
    path = tmp_path / "study.sqlite"
    upgrade(f"sqlite:///{path}")
    choose = _plan(path, tasks._NEXT_LEARNING_SNIPPET.sqlite)
    assert not [step for step in choose if step.startswith("SCAN")], choose
    assert any("COVERING INDEX ix_assignments_snippet_lease" in step for step in choose), choose
    current = _plan(path, tasks._WITH_CURRENT_LEASE.sqlite)
    assert any("ix_assignments_participant_status" in step for step in current), current
    assert not [step for step in current if step.startswith("SCAN")], current
    assert not [step for step in _plan(path, identity._BY_TOKEN.sqlite) if step.startswith("SCAN")]
    answer = _plan(path, answers._ANSWER_CONTEXT.sqlite)
    assert not [step for step in answer if step.startswith("SCAN")], answer
    assert any("(participant_id=? AND response_id=?)" in step for step in answer), answer
    assert any("(public_id=?)" in step for step in answer), answer
    # an earlier snippet of the prefix is looked for by the prefix, never among all the study's
    for statement in (service._REUSABLE, service._INSERT_SNIPPET_UNLESS_REUSABLE):
        reusable = _plan(path, statement.sqlite)
        assert any("USING INDEX ix_snippets_prefix_key (prefix_key=?)" in step for step in reusable), reusable
        assert not [step for step in reusable if "ix_snippets_open" in step or step.startswith("SCAN s")], reusable


def test_the_choice_within_a_set_of_goals_reads_each_snippets_assignments_by_index(tmp_path: Path):
    """With shown_goals a judgement snippet's answers are counted among the participants of one set:
    its assignments found by the snippet, each one's participant by primary key, nothing scanned."""
    path = tmp_path / "study.sqlite"
    upgrade(f"sqlite:///{path}")
    within = _plan(path, tasks._NEXT_JUDGEMENT_SNIPPET_IN_SET.sqlite)
    assert not [step for step in within if step.startswith("SCAN")], within
    assert any(step.startswith("SEARCH a USING") and "(snippet_id=?" in step for step in within), within
    assert "SEARCH o USING INTEGER PRIMARY KEY (rowid=?)" in within, within
    assert "SEARCH me USING INTEGER PRIMARY KEY (rowid=?)" in within, within
    # without shown_goals the choice counts the snippet's running leases from the index alone, as before
    everyone = _plan(path, tasks._NEXT_JUDGEMENT_SNIPPET.sqlite)
    assert any("COVERING INDEX ix_assignments_snippet_lease" in step for step in everyone), everyone
    assert not [step for step in everyone if "participants" in step or step.startswith("SEARCH o")], everyone


def test_lookups_by_a_unique_constraints_first_column_use_that_constraint(tmp_path: Path):
    """Migration 0016 dropped the one-column indexes of responses.participant_id and
    runs.condition_id: the unique constraints that start with those columns find the rows of a
    withdrawal and of a condition's runs, never a scan of the table."""
    path = tmp_path / "study.sqlite"
    upgrade(f"sqlite:///{path}")
    with sqlite3.connect(path) as connection:
        indexes = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'index'")}
    assert not {"ix_responses_participant_id", "ix_runs_condition_id"} & indexes, indexes
    for statement in (
        select(Response.id).where(Response.participant_id == 1).order_by(Response.snippet_id),  # a withdrawal's
        select(Run.id).where(Run.condition_id == 1).order_by(Run.index),
    ):
        plan = _plan(path, str(statement.compile(dialect=sqlite.dialect(), compile_kwargs={"literal_binds": True})))
        assert not [step for step in plan if step.startswith("SCAN")], plan
        assert any("USING COVERING INDEX sqlite_autoindex" in step or "USING INDEX sqlite_autoindex" in step
                   for step in plan), plan  # fmt: skip


def test_every_foreign_key_is_found_by_an_index(tmp_path: Path):
    """Deleting a parent row (a draft replaced, a condition or a model version gone) and a
    withdrawal's flagging of the feedback its guesses gave find the child rows by index: without
    one each reads the whole child table under the write lock (migration 0017; with 375,000
    feedback rows a withdrawal of 50 answers took 1.1 s, replacing a draft of 200 snippets 12 s)."""
    path = tmp_path / "study.sqlite"
    upgrade(f"sqlite:///{path}")
    with sqlite3.connect(path) as connection:
        tables = [row[0] for row in connection.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'")]  # fmt: skip
        unindexed = []
        for table in tables:
            first_columns = {
                connection.execute(f"PRAGMA index_info({index[1]})").fetchone()[2]
                for index in connection.execute(f"PRAGMA index_list({table})")
            }
            first_columns |= {c[1] for c in connection.execute(f"PRAGMA table_info({table})") if c[5] == 1}
            unindexed += [f"{table}.{fk[3]}" for fk in connection.execute(f"PRAGMA foreign_key_list({table})")
                          if fk[3] not in first_columns]  # fmt: skip
    assert unindexed == []
    flagging = _plan(path, "UPDATE feedback SET withdrawn_guesses = withdrawn_guesses + 1"
                           " WHERE snippet_id = 1 AND source = 'participant'")  # fmt: skip
    assert flagging == ["SEARCH feedback USING INDEX ix_feedback_snippet_id (snippet_id=?)"], flagging
    for parent in ("snippets", "conditions", "model_versions"):
        deleting = _plan(path, f"DELETE FROM {parent} WHERE id = 1")  # its foreign keys' actions are in the plan
        assert not [step for step in deleting if step.startswith("SCAN")], (parent, deleting)


def test_the_background_workers_look_for_overdue_snippets_reads_only_open_ones_with_a_deadline(tmp_path: Path):
    """Twice a second the worker looks for the open snippets whose deadline passed: from the
    partial index of the open snippets that have one (migration 0018), in deadline order. It
    read every snippet of the database before (9,000 after a 15-second benchmark)."""
    path = tmp_path / "study.sqlite"
    upgrade(f"sqlite:///{path}")
    statement = overdue_snippets(now=datetime(2026, 1, 1, tzinfo=UTC), limit=100)
    plan = _plan(path, str(statement.compile(dialect=sqlite.dialect(), compile_kwargs={"literal_binds": True})))
    assert plan[0].startswith("SEARCH snippets USING INDEX ix_snippets_deadline (deadline_at"), plan
    assert not [step for step in plan if step.startswith("SCAN") or "TEMP B-TREE" in step], plan
