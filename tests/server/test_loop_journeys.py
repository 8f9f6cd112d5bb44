"""Review of the participant loop (break6): whole participant journeys - practice, attention
checks failed until exclusion, the questionnaire, completion, withdrawal, a judgement study -
played request for request against an app with the loop and one without it
(``create_app(participant_loop=False)``), each on its own copy of the same database. Every
answer must be the same (status, headers, body; a task's id and lease end by shape), and so
must everything stored (responses, participants, runs, feedback, snippets)."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import pytest

from server.migrate import upgrade
from tests.factories import create, learning_config
from tests.server.test_participant_loop import answer_of, client_on, copy_of

TASK = "/api/v1/participant/task"
RESPONSES = "/api/v1/participant/responses"
ITEM = {"path": [[8, 4], [7, 4], [7, 5], [6, 5], [6, 6], [5, 6], [5, 7], [4, 7], [3, 7]], "goal": 0}
PRACTICE = [
    {"path": [[8, 4], [8, 3], [8, 2], [7, 2]], "goal": 1},
    {"path": [[8, 4], [8, 3], [7, 3]], "goal": 1},
]
QUESTIONS = [{"id": "age", "text": "Age?", "kind": "text"}, {"id": "ease", "text": "Ease?", "kind": "text"}]

STUDIES: dict[str, dict[str, Any]] = {
    "learning with practice, attention and a questionnaire": learning_config(
        practice=PRACTICE, attention_checks={"items": [ITEM, ITEM], "every": 2, "max_failures": 5},
        questionnaire=QUESTIONS, tasks_per_participant=6, conditions=[{"observer": "human", "runs": 1}],
        human_feedback={"judged_episodes": "all", "guesses_per_snippet": 1},
    ),
    "learning: attention failed until excluded": learning_config(
        attention_checks={"items": [ITEM, ITEM, ITEM], "every": 1, "max_failures": 2}, tasks_per_participant=10,
        conditions=[{"observer": "human", "runs": 1}], human_feedback={"judged_episodes": [0, 1]},
    ),
    "judgement with practice and a questionnaire": {
        "kind": "judgement", "slug": "study", "environment": "env1", "tasks_per_participant": 5,
        "trajectories": [{"path": ITEM["path"]}], "prefix_fractions": [0.5], "practice": PRACTICE, "questionnaire": QUESTIONS,
    },
}  # fmt: skip

#: Stored columns that differ between two databases however alike (random ids, clocks).
TABLES = {
    "responses": "response_id, participant_id, snippet_id, kind, goal, shown_index, correct, counted, confidence",
    "participants": "id, status, practice_done, tasks_done, attention_done, attention_failures, questionnaire",
    "runs": "id, status, state, episode, step, steps_trained, waiting_snippet_id",
    "feedback": "run_id, seq, episode, step, o_hat, source, snippet_id, guesses, withdrawn_guesses",
    "snippets": "id, kind, status, guesses, guesses_needed, correct_guesses, cells, withdrawn_guesses",
}


def stored(path: Path) -> dict[str, list[tuple[Any, ...]]]:
    with sqlite3.connect(path) as db:
        found = {}
        for table, columns in TABLES.items():
            present = {row[1] for row in db.execute(f"PRAGMA table_info({table})")}
            kept = ", ".join(c for c in columns.split(", ") if c in present)
            found[table] = db.execute(f"SELECT {kept} FROM {table} ORDER BY 1, 2").fetchall()
        return found


#: env1's goals: the attention item's (and the target's) and the other one.
RIGHT, WRONG = [2, 7], [2, 1]


def shown(task: dict[str, Any], cell: list[int]) -> int:
    """Where the goal at ``cell`` is on this participant's screen (goal orders are random)."""
    index: int = next(g["index"] for g in task["task"]["goals"] if g["cell"] == cell)
    return index


def journey(client: Any, token: str) -> list[dict[str, Any]]:
    """A participant answering everything put to them, every other answer the wrong goal (the
    attention checks, which come every other task, fail whatever the goal order), then the
    questionnaire (first incomplete, then whole); every answer of the server in order."""
    headers = {"authorization": f"Bearer {token}"}
    answers: list[dict[str, Any]] = []
    for turn in range(40):
        got = client.get(TASK, headers=headers)
        answers.append(answer_of(got))
        state = got.json()
        if state["status"] == "questionnaire":
            for given in ({"age": "31"}, {"age": "31", "ease": "9"}):
                sent = client.post(
                    "/api/v1/participant/questionnaire", json={"answers": given}, headers=headers
                )
                answers.append(answer_of(sent))
            continue
        if state["status"] != "task":
            break
        body = {
            "response_id": f"response-{turn:04d}",
            "task_id": state["task"]["id"],
            "goal": shown(state, WRONG if turn % 2 else RIGHT),
        }
        answers.append(answer_of(client.post(RESPONSES, json=body, headers=headers)))
        answers.append(answer_of(client.post(RESPONSES, json=body, headers=headers)))  # resent: a duplicate
    return answers


def withdrawal(client: Any, token: str) -> list[dict[str, Any]]:
    headers = {"authorization": f"Bearer {token}"}
    answers = [answer_of(client.post("/api/v1/participant/withdraw", headers=headers))]
    answers.append(answer_of(client.get(TASK, headers=headers)))
    body = {"response_id": "response-late", "task_id": "none", "goal": 0}
    answers.append(answer_of(client.post(RESPONSES, json=body, headers=headers)))
    return answers


@pytest.mark.parametrize("study", STUDIES)
def test_a_whole_journey_is_answered_and_stored_alike_with_and_without_the_loop(tmp_path, study):
    snapshot = tmp_path / "snapshot.sqlite"
    upgrade(f"sqlite:///{snapshot}")
    with client_on(snapshot, participant_loop=False) as client:
        create(client, STUDIES[study])
        joined = client.post(
            "/api/v1/studies/study/participants", json={"consent": True, "PROLIFIC_PID": "p1"}
        )
        token = joined.json()["token"]
    answers, tables = {}, {}
    for loop in (True, False):
        path = copy_of(snapshot, tmp_path / f"loop-{loop}.sqlite")
        with client_on(path, participant_loop=loop) as client:
            answers[loop] = journey(client, token)
            tables[loop] = stored(path)
            answers[loop] += withdrawal(client, token)
        tables[loop]["after withdrawal"] = list(stored(path).items())
    assert len(answers[True]) == len(answers[False])
    for at, (fast, routed) in enumerate(zip(answers[True], answers[False], strict=True)):
        assert fast == routed, at
    assert tables[True] == tables[False]
    # the journey reached what it is about
    kinds = {row[3] for row in tables[True]["responses"]}
    (participant,) = tables[True]["participants"]
    assert kinds == REACHED[study][0] and participant[1] == REACHED[study][1], (kinds, participant)
    assert answers[True][-1]["status"] == 410 and answers[True][-1]["body"]["error"] == "withdrawn"


#: The kinds of answer stored and the participant's status at the end of each journey.
REACHED = {
    "learning with practice, attention and a questionnaire": (
        {"practice", "learning", "attention"},
        "completed",
    ),
    "learning: attention failed until excluded": ({"learning", "attention"}, "excluded"),
    "judgement with practice and a questionnaire": ({"practice", "judgement"}, "completed"),
}
