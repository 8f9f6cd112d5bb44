"""The study builder's routes (server/builder.py): validation as creation does it, the
numbers of `legibility score` and `legibility frontier`, and the judgement panel's tallies."""

from __future__ import annotations

import json

import pytest

from tests.factories import ADMIN, Participant, create

GRID = {
    "name": "five",
    "rows": 5,
    "cols": 5,
    "start": [4, 2],
    "goals": [[0, 4], [0, 0]],
    "target": 0,
    "walls": [[2, 2]],
}
PATH = [[4, 2], [4, 3], [3, 3], [2, 3], [1, 3], [1, 4], [0, 4]]


def judgement(slug: str = "judge", **overrides):
    config = {
        "kind": "judgement",
        "slug": slug,
        "environment": GRID,
        "trajectories": [{"label": "right", "path": PATH}, {"label": "up the left", "path": [[4, 2], [4, 1], [3, 1], [2, 1], [1, 1], [1, 2], [1, 3], [0, 3], [0, 4]]}],
        "prefix_fractions": [0.5, 1.0],
        "tasks_per_participant": 2,
        "participant_quota": 10,
    }
    config.update(overrides)
    return config


def test_validate_answers_ok_or_the_creation_routes_422(app_client):
    ok = app_client.post("/api/v1/admin/builder/validate", json=judgement(), headers=ADMIN)
    assert ok.status_code == 200, ok.text
    assert ok.json()["ok"] is True
    assert {w["field"] for w in ok.json()["warnings"]} == {"completion_url"}  # both paths end at the target
    bad = judgement(environment={**GRID, "walls": [[2, 2], [0, 0]]})  # a goal on a wall
    checked = app_client.post("/api/v1/admin/builder/validate", json=bad, headers=ADMIN)
    created = app_client.post("/api/v1/admin/studies", json=bad, headers=ADMIN)
    assert checked.status_code == created.status_code == 422
    assert checked.json() == created.json()
    assert "goals[1]: cell [0, 0] is a wall" in checked.json()["message"]
    # nothing was stored, and a taken slug is a warning (creation would refuse it with 409)
    assert app_client.get("/api/v1/admin/studies", headers=ADMIN).json() == []
    create(app_client, judgement())
    again = app_client.post("/api/v1/admin/builder/validate", json=judgement(title="[your title]"), headers=ADMIN)
    assert {w["field"] for w in again.json()["warnings"]} >= {"slug", "title"}
    assert app_client.post("/api/v1/admin/builder/validate", json=judgement()).status_code == 401


def test_a_path_that_misses_the_target_is_a_warning(app_client):
    config = judgement(trajectories=[{"path": [[4, 2], [3, 2]]}])
    warnings = app_client.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN).json()["warnings"]
    assert {"field": "trajectories[0].path", "message": "ends at [3, 2], not at the target [0, 4]"} in warnings


def test_score_gives_the_numbers_of_legibility_score(app_client, cli, tmp_path):
    env_file = tmp_path / "five.json"
    env_file.write_text(json.dumps(GRID))
    expected = json.loads(cli("score", "--env-file", str(env_file), "--path", json.dumps(PATH), "--json").stdout)
    answer = app_client.post("/api/v1/admin/builder/score", json={"environment": GRID, "path": PATH}, headers=ADMIN)
    assert answer.status_code == 200, answer.text
    assert answer.json() == expected
    preset = app_client.post("/api/v1/admin/builder/score", json={"environment": "env1", "path": [[8, 4], [7, 4]]},
                             headers=ADMIN)  # fmt: skip
    assert preset.json() == json.loads(cli("score", "--env", "env1", "--path", "[[8, 4], [7, 4]]", "--json").stdout)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"environment": GRID, "path": [[4, 2], [2, 2]]}, "path[1]"),
        ({"environment": GRID, "path": [[0, 1]]}, "path[0]"),
        ({"environment": {**GRID, "start": [2, 2]}, "path": [[2, 2]]}, "environment.start"),
        ({"environment": "env9", "path": [[8, 4]]}, "environment"),
    ],
)
def test_score_refuses_an_illegal_path_or_grid_naming_the_field(app_client, body, field):
    answer = app_client.post("/api/v1/admin/builder/score", json=body, headers=ADMIN)
    assert answer.status_code == 422
    assert answer.json()["errors"][0]["field"] == field
    assert answer.json()["message"].startswith(f"{field}: ")


def test_frontier_gives_the_points_of_legibility_frontier(app_client, cli, tmp_path):
    env_file = tmp_path / "five.json"
    env_file.write_text(json.dumps(GRID))
    expected = json.loads(cli("frontier", "--env-file", str(env_file), "--extra", "4", "--json").stdout)
    answer = app_client.post("/api/v1/admin/builder/frontier", json={"environment": GRID, "extra": 4}, headers=ADMIN)
    assert answer.status_code == 200, answer.text
    assert answer.json()["frontier"] == expected["frontier"]
    assert answer.json()["shortest"] == 6 and answer.json()["environment"]["walls"] == [[2, 2]]
    too_far = app_client.post("/api/v1/admin/builder/frontier", json={"environment": GRID, "extra": 201}, headers=ADMIN)
    assert too_far.status_code == 422


def test_the_judgement_panel_counts_guesses_per_trajectory_and_prefix(app_client):
    create(app_client, judgement())
    target_cell = GRID["goals"][0]
    answered = []
    for i in range(3):
        person = Participant(app_client, "judge")
        for _ in range(2):
            task = person.task()
            assert task["status"] == "task"
            right = i != 2  # the third person names the other goal
            goal = person.shown_index_of(task, target_cell if right else GRID["goals"][1])
            assert person.answer(task, goal=goal).status_code == 200
            answered.append((len(task["task"]["cells"]) - 1, right))
        assert person.task()["status"] == "done"
    panel = app_client.get("/api/v1/admin/studies/judge/judgement", headers=ADMIN)
    assert panel.status_code == 200, panel.text
    body = panel.json()
    assert (body["participant_quota"], body["joined"], body["completed"]) == (10, 3, 3)
    assert body["guesses_target"] == 5  # 10 people x 2 tasks over 4 prefixes
    prefixes = [p for t in body["trajectories"] for p in t["prefixes"]]
    assert sum(p["guesses"] for p in prefixes) == 6
    assert sum(p["target_guesses"] for p in prefixes) == sum(right for _, right in answered)
    first = body["trajectories"][0]
    assert [p["prefix_length"] for p in first["prefixes"]] == [3, 6]
    scored = app_client.post("/api/v1/admin/builder/score", json={"environment": GRID, "path": PATH}, headers=ADMIN)
    probabilities = scored.json()["target_probability"]
    assert [p["model_p_target"] for p in first["prefixes"]] == [probabilities[3], probabilities[6]]
    assert first["model_legibility"] == scored.json()["legibility"]
    for p in prefixes:
        assert p["human_p_target"] == (p["target_guesses"] / p["guesses"] if p["guesses"] else None)
    learning = {"kind": "learning", "slug": "learn", "environment": GRID, "episodes": 1,
                "conditions": [{"observer": "Q-OBS-P", "runs": 1}]}  # fmt: skip
    create(app_client, learning)
    assert app_client.get("/api/v1/admin/studies/learn/judgement", headers=ADMIN).status_code == 409
    assert app_client.get("/api/v1/admin/studies/nope/judgement", headers=ADMIN).status_code == 404


PLANE = {"kind": "plane", "name": "square", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]],
         "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}  # fmt: skip
PLANE_PATH = [[5, 0.5], [3.5, 3], [3, 8]]


def test_score_on_a_plane_gives_the_numbers_of_legibility_score(app_client, cli, tmp_path):
    env_file = tmp_path / "square.json"
    env_file.write_text(json.dumps(PLANE))
    expected = json.loads(cli("score", "--env-file", str(env_file), "--path", json.dumps(PLANE_PATH), "--json").stdout)
    answer = app_client.post("/api/v1/admin/builder/score", json={"environment": PLANE, "path": PLANE_PATH}, headers=ADMIN)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert (body["legibility"], body["target_probability"], body["length"]) == (
        expected["legibility"], expected["target_probability"], expected["length"])
    assert body["path"] == PLANE_PATH and body["env"] == "square"
    assert [row[0] for row in body["goal_probabilities"]] == body["target_probability"]
    assert all(abs(sum(row) - 1) < 1e-12 for row in body["goal_probabilities"])


@pytest.mark.parametrize(
    ("body", "field", "says"),
    [
        ({"environment": PLANE, "path": [[5, 0.5], [5, 8]]}, "path[1]", "segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0"),
        ({"environment": PLANE, "path": [[4, 0.5], [3, 8]]}, "path[0]", "start"),
        ({"environment": {**PLANE, "obstacles": [[[1, 1], [3, 3], [3, 1], [1, 3]]]}, "path": [[5, 0.5]]},
         "environment.obstacles[0]", "not a simple polygon"),
        ({"environment": {**PLANE, "width": -1}, "path": [[5, 0.5]]}, "environment.width", "positive"),
    ],
)
def test_score_on_a_plane_refuses_a_bad_segment_or_plane_naming_the_field(app_client, body, field, says):
    answer = app_client.post("/api/v1/admin/builder/score", json=body, headers=ADMIN)
    assert answer.status_code == 422, answer.text
    assert answer.json()["errors"][0]["field"] == field
    assert says in answer.json()["errors"][0]["message"]


@pytest.mark.parametrize("path", ["/api/v1/admin/builder/validate", "/api/v1/admin/studies"])
def test_a_body_that_is_not_json_is_named_as_such(app_client, path):
    answer = app_client.post(path, content=b'{"kind": judgement}', headers={**ADMIN, "Content-Type": "application/json"})
    assert answer.status_code == 422
    (error,) = answer.json()["errors"]
    assert error["field"] == "body" and error["message"].startswith("not valid JSON at character 9: ")
    assert answer.json()["message"] == error["message"]
