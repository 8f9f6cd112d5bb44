"""A learned-strategy study driven by simulated participants against `legibility serve`, as a
reviewer checks it: nobody asked twice about a cell, a query that gives up a guess still
resolves, integer export columns, field names in refusals. (Written by an independent review of
issue 10; each failed before its fix.)"""

from __future__ import annotations

import json
import math
import random
import threading
import uuid
from collections import Counter

import httpx
import pytest

from tests.factories import ADMIN, create
from tests.servers import Server, free_port

STUDY = {
    "kind": "learning", "slug": "b10", "environment": "env2", "episodes": 40, "seed": 3,
    "tasks_per_participant": 30, "parameters": {"shaping": "cost"},
    "conditions": [{"name": "L", "observer": "human", "runs": 20, "strategy": "learned", "guess_budget": 100},
                   {"observer": "Q-OBS-P", "runs": 3}],
    "human_feedback": {"round_guesses": 10, "guesses_per_query": 2, "max_snippet_cells": 8},
}  # fmt: skip


def _design_reader(task: dict, rng: random.Random) -> int:
    """the method's goal inference, rationality 1.5, lapse 0.05 (env2 has no walls: Manhattan distances)."""
    goals, cells = task["goals"], task["cells"]
    d = lambda a, b: abs(a[0] - b[0]) + abs(a[1] - b[1])  # noqa: E731
    if rng.random() < 0.05:
        return int(rng.choice(goals)["index"])
    weights = [math.exp(1.5 * (d(cells[0], g["cell"]) - d(cells[-1], g["cell"]))) for g in goals]
    return int(rng.choices(goals, weights=weights)[0]["index"])


def _participant(base: str, index: int, seen: dict[str, list[list[list[int]]]]) -> None:
    rng = random.Random(index)
    with httpx.Client(base_url=base, timeout=30) as client:
        pid = f"b10-{index}"
        joined = client.post(
            f"/api/v1/studies/{STUDY['slug']}/participants", json={"consent": True, "PROLIFIC_PID": pid}
        )
        headers = {"Authorization": f"Bearer {joined.json()['token']}"}
        mine: list[list[list[int]]] = []
        for _ in range(200):
            state = client.get("/api/v1/participant/task", headers=headers).json()
            if state["status"] == "wait":
                threading.Event().wait(min(state["retry_after"], 2.0))
                continue
            if state["status"] != "task":
                break
            mine.append(state["task"]["cells"])
            threading.Event().wait(0.2)
            body = {
                "response_id": uuid.uuid4().hex,
                "task_id": state["task"]["id"],
                "goal": _design_reader(state["task"], rng),
            }
            client.post("/api/v1/participant/responses", json=body, headers=headers)
        seen[pid] = mine


@pytest.fixture
def server(tmp_path):
    s = Server(f"sqlite:///{tmp_path / 'b10.sqlite'}", free_port())
    s.start()
    yield s
    s.stop()


def test_nobody_is_shown_the_same_learned_snippet_twice(server: Server) -> None:
    """README: "nobody is asked twice about the same cell ... nobody is shown the same snippet
    twice". Found: 12 people, guesses_per_query 2, round_guesses 10: several were shown the same
    prefix twice (4-5 repeats per run of this study). ``_NEXT_LEARNING_SNIPPET`` excludes only
    snippet *rows* the participant was given (the open-snippet statement); a later model
    version republishes a prefix it ranks high as a new row, and the participant who answered
    the old row is asked again. (``offer_query`` does filter by cell; the open-query path not.)"""
    created = httpx.post(f"{server.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN, timeout=30)
    assert created.status_code == 201, created.text
    seen: dict[str, list[list[list[int]]]] = {}
    threads = [threading.Thread(target=_participant, args=(server.base, i, seen)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(len(v) for v in seen.values()) >= 100  # the budget was spent
    repeats = {
        pid: [json.loads(k) for k, n in Counter(json.dumps(c) for c in cells).items() if n > 1]
        for pid, cells in seen.items()
    }
    assert not any(repeats.values()), repeats
    repeated_cells = {
        pid: [k for k, n in Counter(tuple(c[-1]) for c in cells).items() if n > 1]
        for pid, cells in seen.items()
    }
    assert not any(repeated_cells.values()), repeated_cells


def test_export_integer_columns_are_integers_as_the_codebook_says(server: Server) -> None:
    """The codebook types ``snippets.chosen_by_version``, ``snippets.run``, ``snippets.episode``,
    ``runs.model_version``, ``feedback.snippet``, ``responses.run`` and ``responses.episode`` as
    integer. Found: a column with any null (a learned query has no run or episode; an every-step
    snippet no version) goes through pandas as float, so the export says ``9.0`` / ``54.0``
    (CSV and JSON alike): a version number 9.0 does not join ``model_versions.version`` 9 in R's
    or pandas' typed reads of the CSV without a cast, and contradicts the codebook."""
    study = {**STUDY, "slug": STUDY["slug"], "conditions": [*STUDY["conditions"], {"name": "E", "observer": "human", "runs": 1, "strategy": "every-step"}],
             "human_feedback": {**STUDY["human_feedback"], "judged_episodes": [0]}}  # fmt: skip
    created = httpx.post(f"{server.base}/api/v1/admin/studies", json=study, headers=ADMIN, timeout=30)
    assert created.status_code == 201, created.text
    seen: dict[str, list[list[list[int]]]] = {}
    threads = [threading.Thread(target=_participant, args=(server.base, i, seen)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    export = httpx.get(
        f"{server.base}/api/v1/admin/studies/{study['slug']}/export?format=json", headers=ADMIN, timeout=60
    ).json()
    types = {(row["table"], row["column"]): row["type"] for row in export["codebook"]}
    versions = {row["version"] for row in export["model_versions"]}
    chosen = {row["chosen_by_version"] for row in export["snippets"]} - {None}
    assert chosen and chosen <= versions
    floats = sorted(
        {
            (table, column)
            for table, rows in export.items()
            if isinstance(rows, list) and table != "codebook"
            for row in rows
            for column, value in row.items()
            if types.get((table, column)) == "integer" and isinstance(value, float)
        }
    )
    assert not floats, floats


def test_cross_field_errors_name_the_field_in_errors_too(server: Server) -> None:
    """A learned condition without a budget is refused with 422 and the message names
    ``conditions[0].guess_budget``, but ``errors[0].field`` says ``body`` (model validators),
    while field-level refusals (e.g. ``guess_budget: 0``) put the field there. The dashboard or
    a script that highlights ``errors[].field`` cannot point at the offending field."""
    config = {
        **STUDY,
        "slug": "b10-bad",
        "conditions": [{"observer": "human", "runs": 2, "strategy": "learned"}],
    }
    refused = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert refused.status_code == 422
    body = refused.json()
    assert "conditions[0].guess_budget" in body["message"]
    assert body["errors"][0]["field"] == "conditions[0].guess_budget", body


def test_a_query_that_gives_up_a_guess_while_it_is_leased_still_resolves(app_client) -> None:
    """Seen over real HTTP (PostgreSQL, ``--workers 2``, 10 ``legibility bots``, env2, 50 runs,
    budget 200, guesses_per_query 3): the study never finished. One query stayed ``open`` with
    guesses 2 = guesses_needed 2 and three answered assignments; its third answer was stored
    with ``counted`` false; ``advance_condition`` waits for open queries forever, so the 50 runs
    stayed "learning" and 5 participants were told to wait indefinitely.

    The interleaving: ``offer_query`` reads the open queries without a lock (``free`` = needed -
    guesses - leases = 1), another participant then leases that query's last guess, and
    ``_give_up_one_guess`` takes the guess away anyway (it checks the lease only to decide
    whether to resolve). The leased answer then finds guesses == needed, is not counted, and
    nothing ever resolves the query. Here the interleaving is replayed step by step: the give-up
    that the racing offer makes is called where the race makes it."""
    from sqlalchemy import select

    from server.models import Response, Run, Snippet, utcnow
    from server.runs.learned import _give_up_one_guess
    from server.runs.worker import run_once
    from tests.factories import Participant as P

    config = {**STUDY, "slug": "b10-race", "environment": "env1", "episodes": 20,
              "conditions": [{"observer": "human", "runs": 3, "strategy": "learned", "guess_budget": 3}],
              "human_feedback": {"round_guesses": 3, "guesses_per_query": 3}}  # fmt: skip
    create(app_client, config)
    db = app_client.app.state.db
    run_once(db)  # version 0 and its query for 3 people
    people = [P(app_client, "b10-race") for _ in range(3)]
    tasks = [p.task() for p in people]
    assert len({t["task"]["cells"].__repr__() for t in tasks}) == 1  # the one query, leased thrice
    for p, t in zip(people[:2], tasks[:2], strict=True):
        assert p.answer(t).status_code == 200
    with db.transaction() as session:
        snippet_id = session.scalars(select(Snippet.id).where(Snippet.status == "open")).one()
        _give_up_one_guess(session, snippet_id=snippet_id, now=utcnow())  # the racing offer's give-up
    assert people[2].answer(tasks[2]).status_code == 200  # acknowledged
    for _ in range(5):
        run_once(db)
    with db.transaction() as session:
        snippet = session.get(Snippet, snippet_id)
        counted = session.scalars(select(Response.counted).where(Response.snippet_id == snippet_id)).all()
        runs = session.scalars(select(Run.status)).all()
    assert snippet.status == "resolved", (snippet.status, snippet.guesses, snippet.guesses_needed)
    assert set(runs) == {"done"}
    assert sum(counted) == snippet.guesses_needed
