"""Learning studies on a plane, over HTTP against a live `legibility serve`: the config checked
(the lattice's resolution; a 422 naming the field, nothing stored), policy shaping over the
lattice's 8 moves (a person's guess labelling the step shown, a simulated run the numpy engine's), a
person's task showing a learning snippet as the lattice cells' centres on the plane, the answer
training the run, simulated runs trained by the background worker, the export and the run view
giving points and the lattice's resolution, the learned strategy's queries, and `legibility bots`
training a human condition whose greedy rollouts reach the target, which `legibility analyze`
reports with the lattice's resolution."""

from __future__ import annotations

import base64
import csv
import json
import math
import subprocess
import sys
import time
from decimal import Decimal
from itertools import pairwise

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine

from legibility.engines import SessionSpec, train_sessions
from legibility.lattice import lattice_of
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from legibility.plane import Plane
from server.runs.service import replay_feedback
from tests.factories import ADMIN, ROOT, Participant, run_cli
from tests.servers import Server, free_port, sql, wait_for_runs

SQUARE = {"kind": "plane", "name": "square", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]],
          "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}  # fmt: skip


def learning(slug: str, **overrides: object) -> dict:
    config = {"kind": "learning", "slug": slug, "environment": SQUARE, "resolution": 1.0, "episodes": 3, "seed": 2,
              "conditions": [{"observer": "human", "runs": 1}, {"observer": "Q-OBS-L", "runs": 1}],
              "human_feedback": {"judged_episodes": [0]}, "tasks_per_participant": 5}  # fmt: skip
    return {**config, **overrides}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = Server(f"sqlite:///{tmp_path_factory.mktemp('plane-learning') / 'study.sqlite'}", free_port())
    server.start()
    server.engine = create_engine(server.url)  # the test's own reads beside it (tests.servers.sql)
    yield server
    server.engine.dispose()
    server.stop()


@pytest.fixture
def client(live):
    with httpx.Client(base_url=live.base, timeout=60) as c:
        yield c


def study(client, slug: str) -> dict:
    response = client.get(f"/api/v1/admin/studies/{slug}", headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def is_lattice_path(points: list, *, start: list, h: float) -> bool:
    """Whether ``points`` go from the start by the lattice's moves: stay, h or h sqrt(2)."""
    steps = [math.dist(a, b) for a, b in pairwise(points)]
    centres = all(abs((x - start[0]) / h - round((x - start[0]) / h)) < 1e-9
                  and abs((y - start[1]) / h - round((y - start[1]) / h)) < 1e-9 for x, y in points)  # fmt: skip
    moves = all(min(abs(s - m) for m in (0.0, h, h * math.sqrt(2))) < 1e-9 for s in steps)
    return points[0] == start and centres and moves


@pytest.mark.parametrize(("change", "field", "message"), [
    ({"resolution": 0.05}, "resolution", "0.05 gives 201 x 201 cells, more than 10000: use a coarser one, e.g. 0.12"),
    ({"resolution": 5}, "resolution", "goals[1] [7.0, 8.0] falls in the same lattice cell as goals[0] at resolution 5: use a finer one"),
    ({"resolution": -1}, "resolution", "Input should be greater than 0"),
    ({"environment": "env1"}, "resolution", "a grid has its own cells; a resolution is for a plane's lattice"),
    ({"conditions": [{"observer": "Q-OBS-L", "shaping": "potential"}]}, "conditions[0].shaping",
     "'potential' needs an observer whose O-hat is a function of the cell; conditions[0] (Q-OBS-L)'s depends on "
     "the whole prefix"),
])  # fmt: skip
def test_a_bad_plane_learning_config_is_refused_naming_its_field_and_nothing_is_stored(client, change, field, message):
    response = client.post("/api/v1/admin/studies", json=learning("plane-refused", **change), headers=ADMIN)
    assert response.status_code == 422, response.text
    errors = response.json()["errors"]
    assert {"field": field, "message": message} in [{"field": e["field"], "message": e["message"]} for e in errors]
    assert client.get("/api/v1/admin/studies/plane-refused", headers=ADMIN).status_code == 404


def test_a_person_sees_a_learning_snippet_as_lattice_points_and_the_answer_trains_the_run(client):
    assert client.post("/api/v1/admin/studies", json=learning("plane-learn"), headers=ADMIN).status_code == 201
    person = Participant(client, "plane-learn")
    state = person.task()
    task = state["task"]
    assert task["kind"] == "learning" and task["workspace"]["kind"] == "plane" and "grid" not in task
    assert sorted(g["cell"] for g in task["goals"]) == [[3.0, 8.0], [7.0, 8.0]]
    shown = task["cells"]
    assert len(shown) >= 2 and shown[-1] != shown[0] and is_lattice_path(shown, start=[5.0, 0.5], h=1.0)
    before = study(client, "plane-learn")["runs"][0]
    assert before["observer"] == "human" and before["status"] == "waiting" and before["human_feedback"] == 0
    target = Participant.shown_index_of(state, [3.0, 8.0])
    assert person.answer(state, goal=target).status_code == 200
    after = study(client, "plane-learn")["runs"][0]
    # the guess is the step's O-hat (1 of 1 named the target), and the run moved on to its next snippet
    assert after["human_feedback"] == 1 and after["steps_trained"] > before["steps_trained"]
    exported = client.get("/api/v1/admin/studies/plane-learn/export?format=json", headers=ADMIN).json()
    snippet = next(s for s in exported["snippets"] if s["status"] == "resolved")
    assert json.loads(snippet["cells"]) == shown and snippet["o_hat"] == 1.0
    feedback = [f for f in exported["feedback"] if f["source"] == "participant"]
    assert [(f["o_hat"], f["snippet"]) for f in feedback] == [(1.0, snippet["snippet"])]


def test_simulated_runs_train_and_the_export_gives_points_and_the_resolution(client, live):
    assert client.post("/api/v1/admin/studies", json=learning("plane-export", episodes=40), headers=ADMIN).status_code == 201
    found = wait_for_runs(live, "plane-export", humans=False)
    simulated = next(r for r in found["runs"] if r["observer"] == "Q-OBS-L")
    assert simulated["status"] == "done" and simulated["episode"] == 40
    exported = client.get("/api/v1/admin/studies/plane-export/export?format=json", headers=ADMIN).json()
    assert exported["study"]["lattice"] == {"resolution": 1.0, "rows": 10, "cols": 11}
    run = next(r for r in exported["runs"] if r["observer"] == "Q-OBS-L")
    final = json.loads(run["final_trajectory"])
    assert is_lattice_path(final, start=[5.0, 0.5], h=1.0)
    lattice = lattice_of(Plane.from_dict(SQUARE), 1.0)
    # the run (policy shaping, Q-OBS-L's default form) arrives; its lambda is the polyline's
    # through the centres, by the plane's own quadrature
    forms = {c["observer"]: c["shaping"] for c in exported["conditions"]}
    assert forms["Q-OBS-L"] == "policy" and run["final_reached"], (forms, run)
    assert final[-1] == list(lattice.point(lattice.goals[0])) == [3.0, 8.5]
    plane = Plane.from_dict(SQUARE)
    moving = [p for i, p in enumerate(final) if i == 0 or p != final[i - 1]]
    assert run["final_legibility"] == pytest.approx(plane.legibility(plane.read_path(moving)), abs=1e-6)
    episodes = [e for e in exported["episodes"] if e["run"] == run["run"]]
    assert len(episodes) == 40
    for e in episodes[:3]:
        trajectory = json.loads(e["trajectory"])
        assert len(trajectory) == e["length"] + 1 and is_lattice_path(trajectory, start=[5.0, 0.5], h=1.0)
        assert is_lattice_path(json.loads(e["greedy_trajectory"]), start=[5.0, 0.5], h=1.0)
    # the stored run is the numpy engine's session on the lattice, and the replay of its stored feedback
    state = json.loads(sql(live, "SELECT state FROM runs WHERE id = :id", id=run["run"])[0][0])
    rows = sql(live, "SELECT o_hat, guesses FROM feedback WHERE run_id = :id ORDER BY seq", id=run["run"])
    stored_q = np.frombuffer(base64.b64decode(state["q"]), dtype="<f8").reshape(-1, 8)
    params = LearningParameters.from_dict(state["params"])
    replayed = replay_feedback(state, [o for o, _ in rows], guesses=[n for _, n in rows],
                               fallback=make_observer("Q-OBS-L", sigma=params.sigma))  # fmt: skip
    assert np.array_equal(replayed.q, stored_q)
    batch = train_sessions([SessionSpec(lattice, make_observer("Q-OBS-L", sigma=params.sigma), seed=2, run=0,
                                        episodes=40, params=params)], engine="numpy")  # fmt: skip
    assert np.array_equal(batch.q[0], stored_q)
    detail = client.get(f"/api/v1/admin/studies/plane-export/runs/{run['run']}", headers=ADMIN).json()
    assert detail["environment"]["kind"] == "plane" and detail["environment"]["lattice"]["resolution"] == 1.0
    assert detail["greedy_trajectory"] == final and detail["greedy_reached"] == run["final_reached"]
    dashboard = study(client, "plane-export")["runs"]
    length = next(r for r in dashboard if r["observer"] == "Q-OBS-L")["final_length"]
    assert length == pytest.approx(sum(math.dist(a, b) for a, b in pairwise(final)))  # the polyline's length


def test_a_policy_shaped_plane_study_labels_the_lattices_moves_as_the_numpy_engine(client, live):
    config = learning("plane-policy", episodes=30, parameters={"shaping": "policy", "max_steps": 120})
    created = client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert created.status_code == 201, created.text
    stored = client.get("/api/v1/admin/studies/plane-policy/config", headers=ADMIN).json()
    assert stored["parameters"]["shaping"] == "policy"
    lattice = lattice_of(Plane.from_dict(SQUARE), 1.0)
    # a person's guess of the target labels the step shown (+1 to Delta of its cell and move)
    person = Participant(client, "plane-policy")
    state = person.task()
    shown = state["task"]["cells"]
    assert person.answer(state, goal=Participant.shown_index_of(state, [3.0, 8.0])).status_code == 200
    runs = client.get("/api/v1/admin/studies/plane-policy/export?format=json", headers=ADMIN).json()["runs"]
    human = next(r["run"] for r in runs if r["observer"] == "human")
    delta = json.loads(sql(live, "SELECT state FROM runs WHERE id = :id", id=human)[0][0])["delta"]
    assert len(delta) == lattice.n_cells * 8 and sorted(set(delta)) == [0, 1] and sum(delta) == 1
    cell, move = divmod(delta.index(1), 8)
    assert lattice.points([cell, lattice.transitions[cell, move]]) == shown[-2:]
    # the simulated run, trained by the worker, is the numpy engine's session: Q and Delta
    wait_for_runs(live, "plane-policy", humans=False)
    runs = client.get("/api/v1/admin/studies/plane-policy/export?format=json", headers=ADMIN).json()["runs"]
    simulated = next(r["run"] for r in runs if r["observer"] == "Q-OBS-L")
    run_state = json.loads(sql(live, "SELECT state FROM runs WHERE id = :id", id=simulated)[0][0])
    params = LearningParameters.from_dict(run_state["params"])
    assert params.shaping == "policy"
    batch = train_sessions([SessionSpec(lattice, make_observer("Q-OBS-L", sigma=params.sigma), seed=2, run=0,
                                        episodes=30, params=params)], engine="numpy")  # fmt: skip
    stored_q = np.frombuffer(base64.b64decode(run_state["q"]), dtype="<f8").reshape(-1, 8)
    assert np.array_equal(batch.q[0], stored_q)
    assert batch.delta is not None and run_state["delta"] == batch.delta[0].reshape(-1).tolist()
    assert any(run_state["delta"])


def test_the_learned_strategy_asks_people_about_lattice_prefixes(client):
    config = learning("plane-learned", episodes=30, conditions=[{"observer": "human", "runs": 2}],
                      human_feedback={"strategy": "learned", "guess_budget": 12, "guesses_per_query": 2})  # fmt: skip
    assert client.post("/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 201
    person = Participant(client, "plane-learned")
    deadline = time.monotonic() + 120
    state = person.task()
    while state["status"] == "wait" and time.monotonic() < deadline:
        time.sleep(0.3)  # the first round trains the runs against the fallback, then asks
        state = person.task()
    assert state["status"] == "task", state
    assert is_lattice_path(state["task"]["cells"], start=[5.0, 0.5], h=1.0)
    assert person.answer(state, goal=0).status_code == 200
    runs = study(client, "plane-learned")["runs"]
    assert all(r["status"] == "learning" and r["episode"] == 30 for r in runs)


def test_bots_train_a_plane_learning_study_whose_human_runs_reach_the_target(client, live, tmp_path):
    config = learning("plane-bots", episodes=120, conditions=[{"observer": "human", "runs": 3}],
                      human_feedback={}, tasks_per_participant=100, participant_quota=45)  # fmt: skip
    assert client.post("/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 201
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", live.base, "--study", "plane-bots", "--participants", "45",
         "--rationality", "4", "--lapse", "0", "--not-pilot", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["errors"] == 0 and summary["answered"] > 1000
    runs = study(client, "plane-bots")["runs"]
    assert [r["status"] for r in runs] == ["done", "done", "done"]
    assert all(r["human_feedback"] > 500 for r in runs)
    # the runs' greedy rollouts reach the target, legibly (the Q-OBS-P runs of this plane reach
    # 0.76-0.79); one human run in thirty or so does not (the bots answer in the server's order,
    # so runs differ from sitting to sitting), hence two of three
    reaching = [r["final_legibility"] for r in runs if r["final_reached"]]
    assert len(reaching) >= 2, runs
    assert sum(reaching) / len(reaching) > 0.7, runs
    # the report says the lattice and the runs' outcomes
    analysed = run_cli("analyze", "--db", live.url, "--out", str(tmp_path), "--study", "plane-bots")
    assert analysed.returncode == 0, analysed.stderr
    report = (tmp_path / "report.md").read_text()
    assert "## plane-bots (learning on a plane)" in report
    assert "lattice of resolution 1 (10 x 11 cells)" in report
    assert f"| human | 3 | 3 | {len(reaching)} | " in report
    # and what a grid's learning study gets: the outcomes table (the same analysis.outcomes) and
    # the learning curves per condition, each episode's greedy rollouts
    assert "### Learning outcomes" in report and "![learning curves](plane-bots-learning-curves.png)" in report
    outcomes = list(csv.DictReader((tmp_path / "plane-bots-outcomes.csv").open()))
    assert [(o["condition"], o["runs"], o["successes"]) for o in outcomes] == [("human", "3", str(len(reaching)))]
    assert float(outcomes[0]["mean_legibility"]) == pytest.approx(sum(reaching) / len(reaching))
    # the share of each run's updates that people gave (the rest the fallback observer), as the export has it
    exported = client.get("/api/v1/admin/studies/plane-bots/export?format=json", headers=ADMIN).json()
    shares = [np.mean([f["source"] == "participant" for f in exported["feedback"] if f["run"] == r["run"]])
              for r in exported["runs"]]  # fmt: skip
    assert float(outcomes[0]["human_share"]) == pytest.approx(np.mean(shares)) and min(shares) > 0.1
    assert (tmp_path / "plane-bots-learning-curves.png").stat().st_size > 10_000


def test_a_judgement_study_takes_a_plane_learning_studys_final_trajectories_as_points(client, live):
    # the cost form: both of its runs arrive at this seed (the test is of from_study, not of a form)
    source = learning("plane-source", episodes=120, seed=3, conditions=[{"observer": "Q-OBS-P", "runs": 2, "shaping": "cost"}])
    assert client.post("/api/v1/admin/studies", json=source, headers=ADMIN).status_code == 201
    wait_for_runs(live, "plane-source", humans=False)
    exported = client.get("/api/v1/admin/studies/plane-source/export?format=json", headers=ADMIN).json()
    finals = {r["index"]: (r["final_legibility"], json.loads(r["final_trajectory"])) for r in exported["runs"]}
    assert all(legibility is not None for legibility, _ in finals.values())  # both reach the target
    judged = {"kind": "judgement", "slug": "plane-judged", "environment": SQUARE, "mode": "stop",
              "from_study": {"study": "plane-source", "best": 1, "worst": 0}}  # fmt: skip
    # without its environment a judgement study is on env1, and the error says so and what to set
    unset = client.post("/api/v1/admin/studies", json={k: v for k, v in judged.items() if k != "environment"}, headers=ADMIN)
    assert unset.status_code == 422
    assert unset.json()["message"] == (
        "from_study.study: 'plane-source' learned on the plane 'square', this study is on the preset 'env1' (no "
        "environment was given: the default is 'env1'): set environment to the learning study's")
    created = client.post("/api/v1/admin/studies", json=judged, headers=ADMIN)
    assert created.status_code == 201, created.text
    snippets = client.get("/api/v1/admin/studies/plane-judged/export?format=json", headers=ADMIN).json()["snippets"]
    [trajectory] = {s["trajectory"] for s in snippets if s["kind"] == "judgement"}
    best = max(finals.values())[1]
    # the most legible run's greedy rollout, as the lattice centres, each blocked move (no time) left out
    assert json.loads(trajectory) == [p for i, p in enumerate(best) if i == 0 or p != best[i - 1]]
    assert [s["label"] for s in snippets] == ["plane-source/Q-OBS-P/run " + str(max(finals, key=lambda i: finals[i][0]))]


def test_a_study_without_a_resolution_stores_the_default_one(client):
    config = {k: v for k, v in learning("plane-default").items() if k != "resolution"}
    assert client.post("/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 201
    stored = client.get("/api/v1/admin/studies/plane-default/config", headers=ADMIN).json()
    assert stored["resolution"] == 10 / 16  # the longer side / 16 (legibility.lattice.default_resolution)
    # each condition naming no form gets its observer's default, on a plane as on a grid
    assert [(c["observer"], c["shaping"]) for c in stored["conditions"]] == [("human", "cost"), ("Q-OBS-L", "policy")]
    exported = client.get("/api/v1/admin/studies/plane-default/export?format=json", headers=ADMIN).json()
    assert exported["study"]["lattice"] == {"resolution": 0.625, "rows": 16, "cols": 17}


#: The independent tester's slow plane: 12 x 8, a wall across most of its width (9 corners), 3 goals.
WALL = {"kind": "plane", "name": "wall", "width": 12, "height": 8, "start": [6, 0.5], "goals": [[2, 7], [6, 7], [10, 7]],
        "obstacles": [[[1, 3], [4, 3], [6, 3.5], [8, 3], [11, 3], [11, 4], [8, 4.5], [4, 4.5], [1, 4]]]}  # fmt: skip


def test_a_lattice_too_costly_to_prepare_is_refused_naming_a_resolution_that_passes(client):
    # 9,801 cells x (9 corners + 3 goals + 4)^2: some 15 s of preparation (benchmarks/lattice_preparation.py)
    config = learning("plane-costly", environment=WALL, resolution=0.1)
    refused = client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert refused.status_code == 422, refused.text
    [error] = [e for e in refused.json()["errors"] if e["field"] == "resolution"]
    assert error["message"] == (
        "0.1 gives 9801 cells; with 9 corners and 3 goals that is 9801 x (12 + 4)^2 = 2,509,056 units of "
        "preparation, more than 800,000 (some seconds): use a coarser one, e.g. 0.18")
    assert client.get("/api/v1/admin/studies/plane-costly", headers=ADMIN).status_code == 404
    # the builder says the same before anything is saved
    checked = client.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN)
    assert any(e["field"] == "resolution" and "e.g. 0.18" in e["message"] for e in checked.json()["errors"]), checked.text
    # the resolution it names passes, and one a little finer does not
    assert client.post("/api/v1/admin/studies", json={**config, "resolution": 0.18}, headers=ADMIN).status_code == 201
    finer = client.post("/api/v1/admin/studies", json={**config, "slug": "plane-finer", "resolution": 0.17}, headers=ADMIN)
    assert finer.status_code == 422 and "e.g. 0.18" in finer.text


def test_creation_warns_when_a_plane_human_run_needs_more_guesses_than_the_quota(client):
    # every episode judged (the default): a lattice's episodes are long, so up to max_snippet_cells - 1
    # = 19 snippets an episode; 2 runs x 60 episodes x 19 = 2,280 guesses, more than 100 x 20
    config = learning("plane-quota", episodes=60, conditions=[{"observer": "human", "runs": 2}], human_feedback={},
                      tasks_per_participant=20)  # fmt: skip
    lattice = lattice_of(Plane.from_dict(SQUARE), 1.0)
    shortest = int(lattice.moves_from_start()[lattice.target_index])  # moves from the start to the target
    expected = (
        f"participant_quota: the human conditions may need 2,280 guesses (2 runs x 60 judged episodes x up to "
        f"19 snippets ({shortest - 1} if it takes the shortest path) x 1 guess; {2 * 60 * (shortest - 1):,} if every "
        "episode takes the shortest path, fewer when identical prefixes are reused), more than the quota gives: "
        "100 participants x 20 tasks = 2,000; a run waits when the quota is full: raise participant_quota to 114 "
        "or tasks_per_participant"
    )
    created = client.post("/api/v1/admin/studies?draft=true", json=config, headers=ADMIN)
    assert created.status_code == 201, created.text
    assert created.json()["warnings"] == [expected]
    # the builder's validation and a draft's new config say it too; a quota that suffices says nothing
    checked = client.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN).json()["warnings"]
    assert {"field": "participant_quota", "message": expected.split(": ", 1)[1]} in checked
    replaced = client.put("/api/v1/admin/studies/plane-quota/config", json={**config, "participant_quota": 114},
                          headers=ADMIN)  # fmt: skip
    assert replaced.status_code == 200 and replaced.json()["warnings"] == [], replaced.text
    # judging every 4th step asks ceil(19 / 4) = 5 snippets an episode at most: 600 guesses, within the quota
    sparse = {**config, "slug": "plane-quota-sparse", "human_feedback": {"every_steps": 4}}
    assert client.post("/api/v1/admin/studies", json=sparse, headers=ADMIN).json()["warnings"] == []


def on_the_lattice_exactly(points: list, *, start: list, h: str) -> bool:
    """Whether each coordinate is the decimal start + k h itself (no 3.4000000000000004)."""
    step = Decimal(h)
    return all(v == float(Decimal(str(s)) + round((v - s) / float(step)) * step)
               for point in points for v, s in zip(point, start, strict=True))  # fmt: skip


def test_served_lattice_points_are_clean_decimals_that_score_the_same(client, live, tmp_path):
    # at 0.7 the start 5 + (-2) x 0.7 would be 3.5999999999999996 unrounded
    config = learning("plane-clean", resolution=0.7, episodes=40, seed=3)
    assert client.post("/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 201
    shown = Participant(client, "plane-clean").task()["task"]["cells"]  # what the page is sent
    assert len(shown) >= 2 and on_the_lattice_exactly(shown, start=[5, 0.5], h="0.7")
    wait_for_runs(live, "plane-clean", humans=False)
    exported = client.get("/api/v1/admin/studies/plane-clean/export?format=json", headers=ADMIN).json()
    trajectories = [json.loads(e["trajectory"]) for e in exported["episodes"]]
    assert all(on_the_lattice_exactly(t, start=[5, 0.5], h="0.7") for t in trajectories)
    run = next(r for r in exported["runs"] if r["observer"] == "Q-OBS-L")
    final = json.loads(run["final_trajectory"])
    assert run["final_reached"] and on_the_lattice_exactly(final, start=[5, 0.5], h="0.7")
    # `legibility score` of the exported points gives the run's lambda
    (tmp_path / "square.json").write_text(json.dumps(SQUARE))
    moving = [p for i, p in enumerate(final) if i == 0 or p != final[i - 1]]
    scored = run_cli("score", "--env-file", str(tmp_path / "square.json"), "--path", json.dumps(moving), "--json")
    assert json.loads(scored.stdout)["legibility"] == pytest.approx(run["final_legibility"], abs=1e-9)
