"""What resolving a snippet costs, piece by piece: the way before session 6 against this one, side by side.

    python benchmarks/resolving.py [--repeat 7]

On the steps of throughput.py's study (env1, 120 episodes, every step judged, max_snippet_cells
20, fallback Q-OBS-P), each figure the best of ``--repeat`` runs in thread CPU time, in
microseconds per answer unless it says otherwise:

* the fallback stretch of a run's first 100 answers, stopped by ``stop(snippet)`` (a snippet
  built before every step, is_readable_prefix of its cells) against ``stop_at`` (told the
  prefix's length, whether it moved and its last cell);
* 20 feedback rows built and inserted on a migrated SQLite file: dicts and ``executemany`` of a
  named one-row statement, tuples and ``executemany``, tuples in multi-row statements, and a
  model's rows without their snippet and guesses (written as literals: ``StepRows.insert``);
* the learner from its state text: ``from_json`` against the kept learner (server.runs.learners);
* a 20-cell snippet's prefix key and cells JSON: ``json.dumps`` of its cells against each
  cell's JSON written once;
* the next snippet's INSERT and its id: ``RETURNING id`` against SQLite's ``lastrowid``;
* ``Driver.time`` of the unit's ``now``, converted at each call against kept (per call);
* a kept learner told the same fallback observer instance, against a new one (per answer).
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import sys
import tempfile
import time
from collections.abc import Callable
from datetime import UTC
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from learner_step import best  # noqa: E402  (one timer for the benchmarks of a step)

from legibility.environment import PRESETS  # noqa: E402
from legibility.learner import (  # noqa: E402
    Snippet,
    StepLearner,
    is_readable_end,
)
from legibility.observers import make_observer  # noqa: E402
from legibility.planning import is_readable_prefix  # noqa: E402
from server.db import Database  # noqa: E402
from server.driver import Driver, Sql  # noqa: E402
from server.migrate import upgrade  # noqa: E402
from server.models import utcnow  # noqa: E402
from server.runs.learners import LearnerCache  # noqa: E402
from server.runs.service import (  # noqa: E402
    _FEEDBACK_COLUMNS,
    _INSERT_FEEDBACK,
    _INSERT_SNIPPET,
    StepRows,
    _environment_json,
    cells_json,
    model_observer,
    prefix_key_of_indices,
)
from server.studies.configs_schema import LearningStudyConfig  # noqa: E402
from server.studies.service import create_study  # noqa: E402

ENV = PRESETS["env1"]
STUDY = {
    "kind": "learning", "slug": "s", "environment": "env1", "episodes": 120, "seed": 1,
    "conditions": [{"observer": "human", "runs": 1}], "human_feedback": {"judged_episodes": "all"},
    "tasks_per_participant": 10,
}  # fmt: skip
POLICY = LearningStudyConfig.model_validate(STUDY).human_feedback
LIMIT = POLICY.max_snippet_cells


def judged_snippet(snippet: Snippet) -> bool:
    """The server's stop test before: the snippet's judges() and is_readable_prefix of its cells."""
    return POLICY.judges(snippet.episode, snippet.steps) and is_readable_prefix(
        ENV, snippet.indices, max_snippet_cells=LIMIT
    )


def judged_prefix(*, episode: int, steps: int, moved: bool, last: int) -> bool:
    """The server's stop test now (server.runs.service _advance_human)."""
    return is_readable_end(
        ENV, cells=steps + 1, moved=moved, last=last, max_snippet_cells=LIMIT
    ) and POLICY.judges(episode, steps)


def first_answers(*, cheap: bool, answers: int = 100) -> float:
    """Thread time of the fallback stretches of a run's first ``answers`` answers, per answer."""
    fallback = make_observer("Q-OBS-P")
    learner = StepLearner(ENV, seed=1, run=0, episodes=120)
    spent = 0
    for _ in range(answers + 1):
        start = time.thread_time_ns()
        if cheap:
            learner.advance_with_model(fallback, stop_at=judged_prefix)
        else:
            learner.advance_with_model(fallback, stop=judged_snippet)
        spent += time.thread_time_ns() - start
        learner.feedback(1.0)
    return spent / answers / 1000


def stop_tests(repeat: int) -> list[tuple[str, float, float]]:
    before = min(first_answers(cheap=False) for _ in range(repeat))
    after = min(first_answers(cheap=True) for _ in range(repeat))
    return [("fallback steps of a run's first 100 answers: the stop test", before, after)]


def _database_with_the_study(name: str) -> Database:
    """A fresh SQLite file, migrated, holding ``STUDY``."""
    url = f"sqlite:///{tempfile.mkdtemp()}/{name}.sqlite"
    upgrade(url)
    db = Database(url)
    with db.transaction() as session:
        create_study(session, config=LearningStudyConfig.model_validate(STUDY), now=utcnow())
    return db


def rows(repeat: int) -> list[tuple[str, float, float, float, float]]:
    """20 feedback rows as an answer early in a run has them, built and inserted four ways."""
    db = _database_with_the_study("rows")
    records = StepLearner(ENV, seed=1, run=3, episodes=120).advance_with_model(
        make_observer("Q-OBS-P"), max_steps=20
    )
    seqs = itertools.count(10_000)
    named = Sql(f"INSERT INTO feedback ({', '.join(_FEEDBACK_COLUMNS)}, withdrawn_guesses) "
                f"VALUES ({', '.join(':' + c for c in _FEEDBACK_COLUMNS)}, 0)")  # fmt: skip
    one = Sql(f"INSERT INTO feedback ({', '.join(_FEEDBACK_COLUMNS)}, withdrawn_guesses) "
              f"VALUES ({', '.join(['?'] * len(_FEEDBACK_COLUMNS))}, 0)", positional=True)  # fmt: skip
    try:
        with db.transaction() as session:
            driver = Driver.of(session)

            def as_dicts() -> None:
                driver.many(named, [{"run_id": 1, "seq": next(seqs), "episode": r.episode, "step": r.step,
                                     "o_hat": float(r.o_hat), "source": "model:Q-OBS-P", "snippet_id": None,
                                     "guesses": 0} for r in records])  # fmt: skip

            def tuples(insert: Callable[[list[tuple[Any, ...]]], None]) -> Callable[[], None]:
                def run() -> None:  # every value bound, a model's rows too (session 6)
                    step_rows = StepRows()
                    step_rows.add(1, records, source="model:Q-OBS-P", env=ENV)
                    insert([(r[0], next(seqs), *r[2:], None, 0) for r in step_rows.feedback])

                return run

            def model_rows() -> None:  # a model's rows without snippet and guesses, written as literals
                step_rows = StepRows()
                step_rows.add(1, records, source="model:Q-OBS-P", env=ENV)
                step_rows.feedback = [(r[0], next(seqs), *r[2:]) for r in step_rows.feedback]
                step_rows.insert(driver)

            ways = [
                as_dicts,
                tuples(lambda rs: driver.many(one, rs)),
                tuples(lambda rs: driver.insert(_INSERT_FEEDBACK, rs)),
                model_rows,
            ]
            figures = [best(way, number=200, repeat=repeat) for way in ways]
    finally:
        db.dispose()
    return [("20 feedback rows built and inserted (dicts / executemany / multi-row / model rows' literals)",
             *figures)]  # fmt: skip


def publishing(repeat: int) -> list[tuple[str, float, float]]:
    """The next snippet's INSERT and its id: RETURNING id against SQLite's lastrowid."""
    db = _database_with_the_study("publish")
    keys = (f"{n:064d}" for n in itertools.count())
    returning = Sql(_INSERT_SNIPPET.sqlite + " RETURNING id")
    try:
        with db.transaction() as session:
            driver = Driver.of(session)

            def params() -> dict[str, Any]:
                return {"study_id": 1, "run_id": 1, "episode": 0, "step": 3, "cells": "[[8, 4], [7, 4]]",
                        "prefix_key": next(keys), "target_goal": 0, "guesses_needed": 1,
                        "created_at": "2026-12-15 06:01:02.000007", "deadline_at": None}  # fmt: skip

            def before() -> int:
                row = driver.one(returning, params())
                assert row is not None
                return int(row[0])

            figures = [best(way, number=1000, repeat=repeat)
                       for way in (before, lambda: driver.insert_id(_INSERT_SNIPPET, params()))]  # fmt: skip
    finally:
        db.dispose()
    return [("the next snippet's INSERT and its id: RETURNING id / lastrowid", *figures)]


def parsing(repeat: int) -> list[tuple[str, float, float]]:
    learner = StepLearner(ENV, seed=1, run=0, episodes=120)
    fallback = make_observer("Q-OBS-P")
    for _ in range(100):  # a run waiting for people, 100 answers in
        learner.advance_with_model(fallback, stop_at=judged_prefix)
        learner.feedback(1.0)
    learner.advance_with_model(fallback, stop_at=judged_prefix)
    text, cache = learner.to_json(), LearnerCache()

    def kept() -> None:
        cache.keep("db", 1, state=text, learner=cache.take("db", 1, state=text))

    return [("the learner from its state text: from_json / the kept one (take + keep)",
             best(lambda: StepLearner.from_json(text), number=2000, repeat=repeat),
             best(kept, number=2000, repeat=repeat))]  # fmt: skip


def keys(repeat: int) -> list[tuple[str, float, float]]:
    learner = StepLearner(ENV, seed=1, run=0, episodes=120)
    while learner.step < LIMIT - 2:
        learner.feedback(0.5)
    snippet = learner.propose()
    assert snippet is not None and len(snippet.indices) == LIMIT

    def before() -> tuple[str, str]:
        cells = list(snippet.cells)
        text = f"[{_environment_json(ENV)},{json.dumps([list(c) for c in cells], separators=(',', ':'))}]"
        return hashlib.sha256(text.encode()).hexdigest(), json.dumps([list(c) for c in snippet.cells])

    def after() -> tuple[str, str]:
        return prefix_key_of_indices(ENV, snippet.indices), cells_json(ENV, snippet.indices)

    assert before() == after()
    return [("a 20-cell snippet's prefix key and cells JSON", best(before, number=5000, repeat=repeat),
             best(after, number=5000, repeat=repeat))]  # fmt: skip


def times(repeat: int) -> list[tuple[str, float, float]]:
    now, driver = utcnow(), Driver(connection=None, postgres=False)

    def converted() -> str:
        return now.astimezone(UTC).replace(tzinfo=None).isoformat(" ", "microseconds")

    return [("Driver.time of the unit's now, per call: converted / kept", best(converted, number=20_000, repeat=repeat),
             best(lambda: driver.time(now), number=20_000, repeat=repeat))]  # fmt: skip


def observers(repeat: int) -> list[tuple[str, float, float]]:
    learner = StepLearner(ENV, seed=1, run=0, episodes=120)
    return [("the fallback observer's O-hat source: a new instance / the same",
             best(lambda: learner.advance_with_model(make_observer("Q-OBS-P"), max_steps=0), number=5000, repeat=repeat),
             best(lambda: learner.advance_with_model(model_observer("Q-OBS-P", sigma=0.3), max_steps=0), number=5000,
                  repeat=repeat))]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    print(f"{'measure (us)':<82} {'before':>8} {'after':>8}")
    for line in [*stop_tests(args.repeat), *rows(args.repeat), *publishing(args.repeat), *parsing(args.repeat),
                 *keys(args.repeat),
                 *times(args.repeat), *observers(args.repeat)]:  # fmt: skip
        label, *figures = line
        print(f"{label:<82} " + " ".join(f"{f:>8.2f}" for f in figures))


if __name__ == "__main__":
    main()
