"""``shown_goals`` on a plane judgement study (issues 25 and 26), as a researcher, participants and
`legibility bots` meet it over HTTP against a live server: the config checked as on a grid (a
422 naming the set), each participant given one set in turn and a task that lists only those
goals (prefix and stop modes), a goal index past the ones shown refused, the export saying who
saw what, the bots' belief renormalised over the goals they see, and `legibility analyze`
fitting each answer over the goals its participant saw."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import uuid
from collections import Counter

import httpx
import numpy as np
import pytest

from analysis.data import read_study
from analysis.plane import PlaneStudy, fitted_rationality, plane_answers
from cli.bots import goal_beliefs
from legibility.plane import Plane
from tests.factories import ADMIN, ROOT, run_cli
from tests.servers import Server, free_port

#: The env5 plane template: three goals, the target (4.5, 7.5) between two others.
TEMPLATE = json.loads((ROOT / "server/studies/templates/env5_plane_judgement.json").read_text())
GOALS = [tuple(g) for g in TEMPLATE["environment"]["goals"]]
STUDIES = "/api/v1/admin/studies"


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = Server(f"sqlite:///{tmp_path_factory.mktemp('plane-shown') / 'study.sqlite'}", free_port())
    server.start()
    yield server
    server.stop()


def study(slug: str, **overrides: object) -> dict:
    return {**TEMPLATE, "slug": slug, "tasks_per_participant": 3, **overrides}


def post(live: Server, path: str, **kwargs: object) -> httpx.Response:
    return httpx.post(f"{live.base}{path}", timeout=30, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("shown", "message"),
    [
        ([[0, 3]], "shown_goals[0]: no goal 3 in the environment (goals 0..2)"),
        ([[0, 1], [1, 2]], "shown_goals[1]: must show goal 0 (the target"),
        ([[0, 1], [1, 0]], "shown_goals[1]: the same set as an earlier one"),
        ([[0, 0]], "shown_goals[0]: a goal is named twice"),
    ],
)
def test_shown_goals_that_cannot_work_on_a_plane_are_refused_with_the_set_named(live, shown, message):
    slug = f"refused-{uuid.uuid4().hex[:6]}"
    refused = post(live, STUDIES, json=study(slug, shown_goals=shown), headers=ADMIN)
    assert refused.status_code == 422, refused.text
    field, words = message.split(": ", 1)
    assert [e for e in refused.json()["errors"] if e["field"] == field and e["message"].startswith(words)], refused.text
    assert httpx.get(f"{live.base}{STUDIES}/{slug}", headers=ADMIN).status_code == 404  # nothing stored


def _join(live: Server, slug: str, pid: str) -> dict:
    joined = post(live, f"/api/v1/studies/{slug}/participants", json={"consent": True, "PROLIFIC_PID": pid})
    assert joined.status_code == 200, joined.text
    body: dict = joined.json()
    return body


@pytest.mark.parametrize("mode", ["prefix", "stop"])
def test_each_participant_sees_their_set_of_goals_and_names_only_those(live, mode):
    slug = f"shown-{mode}"
    sets = [{0, 1}, {0, 2}]
    created = post(live, STUDIES, json=study(slug, mode=mode, shown_goals=[[0, 1], [0, 2]]), headers=ADMIN)
    assert created.status_code == 201, created.text
    seen_by: dict[str, set[int]] = {}
    named: dict[str, int] = {}
    for n in range(4):
        joined = _join(live, slug, f"{mode}-{n}")
        headers = {"Authorization": f"Bearer {joined['token']}"}
        task = httpx.get(f"{live.base}/api/v1/participant/task", headers=headers).json()["task"]
        assert task["mode"] == mode and task["workspace"]["kind"] == "plane"
        shown = {GOALS.index(tuple(g["cell"])) for g in task["goals"]}
        assert shown == sets[n % 2]  # the sets in turn, the unseen goal nowhere in the task
        assert len(task["goals"]) == 2 and "goals" not in task["workspace"]
        seen_by[joined["participant_id"]] = shown
        # a third goal is not one of the two shown: refused, naming the field, nothing stored
        answer = {"response_id": uuid.uuid4().hex, "task_id": task["id"], "goal": 2,
                  **({"fraction_shown": 0.5, "stop_step": 1} if mode == "stop" else {})}  # fmt: skip
        bad = post(live, "/api/v1/participant/responses", json=answer, headers=headers)
        assert bad.status_code == 422, bad.text
        assert bad.json()["errors"] == [{"field": "goal", "message": "2 is not one of the 2 goals shown"}]
        other = next(g for g in task["goals"] if GOALS.index(tuple(g["cell"])) != 0)  # goal 1 or 2: not the target
        good = post(live, "/api/v1/participant/responses", headers=headers,
                    json={**answer, "response_id": uuid.uuid4().hex, "goal": other["index"]})  # fmt: skip
        assert good.status_code == 200, good.text
        named[joined["participant_id"]] = GOALS.index(tuple(other["cell"]))
    tables = httpx.get(f"{live.base}{STUDIES}/{slug}/export", headers=ADMIN, params={"format": "json"}).json()
    assert {p["participant"]: set(json.loads(p["shown_goals"])) for p in tables["participants"]} == seen_by
    # each answer is stored as the environment's goal the participant named
    assert {r["participant"]: r["guess"] for r in tables["judgements"]} == named
    # the model's P(target) beside each answer is over the goals its participant saw: the plane
    # those goals alone (Plane.known, the prior renormalised), as the analysis fits the answers
    plane = Plane.from_dict(TEMPLATE["environment"])
    paths = {s["position"]: plane.read_path(json.loads(s["trajectory"])) for s in tables["snippets"] if s["kind"] == "judgement"}
    for row in tables["judgements"]:
        seen = sorted(seen_by[row["participant"]])
        prefix = paths[row["trajectory"]].cut(row["fraction_shown"])
        expected = plane.known(seen).goal_probabilities(prefix)[-1, seen.index(0)]
        every = plane.goal_probabilities(prefix)[-1, 0]
        assert row["model_target_probability"] == pytest.approx(expected, abs=1e-9)  # exported to 10 decimals
        assert abs(expected - every) > 1e-3  # it differs from the belief over all three goals
    # the dashboard's panel: each prefix's model P is the sets' P weighted by the answers from each
    # (people's share beside the model of the goals they saw), the plain mean before any answer
    def snippet_of(trajectory: int, fraction: float) -> tuple[int, float | None]:
        return trajectory, round(fraction, 6) if mode == "prefix" else None  # stop: one snippet a trajectory

    answers = Counter((snippet_of(r["trajectory"], r["fraction_shown"]), frozenset(seen_by[r["participant"]]))
                      for r in tables["judgements"])  # fmt: skip
    panel = httpx.get(f"{live.base}{STUDIES}/{slug}/judgement", headers=ADMIN).json()
    for trajectory in panel["trajectories"]:
        path = paths[trajectory["position"]]
        for x in trajectory["prefixes"]:
            prefix = path.cut(x["fraction"]) if mode == "prefix" else path  # stop: its snippet is the whole path
            each = [plane.known(sorted(g)).goal_probabilities(prefix)[-1, 0] for g in sets]
            weights = [answers[(snippet_of(trajectory["position"], x["fraction"]), frozenset(g))] for g in sets]
            weights = weights if sum(weights) else [1, 1]
            expected = sum(p * w for p, w in zip(each, weights, strict=True)) / sum(weights)
            assert x["model_p_target"] == pytest.approx(expected, abs=1e-9)


def test_a_bot_believes_in_the_goals_it_sees_renormalised(live):
    slug = "shown-belief"
    assert post(live, STUDIES, json=study(slug, mode="prefix", shown_goals=[[0, 2]]), headers=ADMIN).status_code == 201
    token = _join(live, slug, "belief")["token"]
    task = httpx.get(f"{live.base}/api/v1/participant/task", headers={"Authorization": f"Bearer {token}"}).json()["task"]
    belief = goal_beliefs(task, model="Q-OBS-P", rationality=2.0)
    # the observer who knows goals 0 and 2 only: the plane's posterior at rationality 2 over those two
    plane = Plane.from_dict({**TEMPLATE["environment"], "rationality": 2.0})
    here = np.array([task["cells"][-1][:2]])
    expected = plane.known([0, 2]).probabilities_at(here)[0]
    shown = [GOALS.index(tuple(g["cell"])) for g in task["goals"]]
    assert dict(zip(shown, belief, strict=True)) == pytest.approx({0: expected[0], 2: expected[1]}, abs=1e-9)
    assert sum(belief) == pytest.approx(1.0)


def csv_rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def test_bots_and_analyze_on_a_plane_study_with_shown_goals(live, tmp_path):
    """40 Boltzmann bots of rationality 2 on the env5 template, each shown the target and one other
    goal; `legibility analyze` fits each answer over its participant's two goals."""
    slug = "shown-analysed"
    config = study(slug, mode="prefix", prefix_fractions=[0.2, 0.4, 0.6], shown_goals=[[0, 1], [0, 2]])
    assert post(live, STUDIES, json=config, headers=ADMIN).status_code == 201
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", live.base, "--study", slug, "--participants", "40",
         "--rationality", "2", "--lapse", "0", "--not-pilot", "--seed", "7", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["errors"] == 0
    stored = read_study(live.url, slug)
    seen = {p: tuple(json.loads(g)) for p, g in zip(*stored.tables["participants"][["participant", "shown_goals"]].T.values, strict=True)}
    assert sorted(set(seen.values())) == [(0, 1), (0, 2)]
    judgements = stored.tables["judgements"]
    assert len(judgements) == 120
    # a bot never names a goal it was not shown
    assert all(int(g) in seen[p] for p, g in zip(judgements["participant"], judgements["guess"], strict=True))

    out = tmp_path / "report"
    run_cli("analyze", "--db", live.url, "--study", slug, "--out", str(out))
    folder = out / f"{slug}-plane"
    by_set = csv_rows((folder / "plane_shown_goals.csv").read_text())
    assert [(r["shown_goals"], int(r["participants"]), int(r["n"])) for r in by_set] == [
        ("[0, 1]", 20, 60), ("[0, 2]", 20, 60)
    ]
    assert "### Per set of goals shown" in (out / "report.md").read_text()
    pooled = csv_rows((folder / "plane_rationality.csv").read_text())[0]
    answers = plane_answers(judgements, stored.tables["participants"])
    plane_study = PlaneStudy.from_config(config)
    own = fitted_rationality(answers, plane_study).iloc[0]
    assert float(pooled["rationality"]) == pytest.approx(own["rationality"], rel=1e-6)
    # every answer over two goals: the uniform guesser's LL is -n log 2, not -n log 3
    assert float(pooled["uniform_log_likelihood"]) == pytest.approx(-120 * np.log(2))
    # the bots' rationality lies in the 99.99 % interval of the fit over the goals they saw
    sure = fitted_rationality(answers, plane_study, level=0.9999).iloc[0]
    assert sure["rationality_low"] <= 2.0 <= sure["rationality_high"], sure.to_dict()
