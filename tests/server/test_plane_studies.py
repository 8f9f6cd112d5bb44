"""Judgement studies on a plane, as a researcher and participants meet them over HTTP: the config
checked by the plane's rules (a 422 naming the field, nothing stored), the task a page gets
(the plane without its target, the prefix cut at its fraction, a stop-mode playback that stops
short of the goal), the fraction shown recorded, the export's judgements table beside the
model's P(target) there, the trajectory import (CLI and route), and `legibility bots` on planes."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import zipfile

import httpx
import pytest

from analysis.data import read_study
from analysis.plane import PlaneStudy, fitted_rationality, plane_answers
from legibility.plane import Plane
from tests.factories import ADMIN, ROOT, Participant, create, run_cli
from tests.servers import Server, free_port

#: docs/plane.md's worked example: the straight path to the target has lambda 0.64059.
WORKED = {"kind": "plane", "name": "worked", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]]}
SQUARE = {**WORKED, "name": "square", "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}
STRAIGHT = [[5, 0.5], [3, 8]]
LEFT = [[5, 0.5], [3.5, 3], [3, 8]]
TIMED = [[5, 0.5, 0], [3.5, 3, 1], [3, 8, 4]]
#: What planeanalysis reads: keep these names.
ANALYSIS_COLUMNS = ["participant", "trajectory", "fraction_shown", "guess", "target", "confidence", "response_time_ms"]


def judgement(slug: str, **overrides: object) -> dict:
    config = {"kind": "judgement", "slug": slug, "environment": SQUARE, "ask_confidence": True,
              "trajectories": [{"label": "left", "path": LEFT}, {"label": "timed", "path": TIMED}]}  # fmt: skip
    return {**config, **overrides}


def test_a_prefix_task_shows_the_plane_and_the_path_cut_at_its_fraction(app_client):
    create(app_client, judgement("plane-prefix", prefix_fractions=[0.5], tasks_per_participant=2))
    person = Participant(app_client, "plane-prefix")
    seen = {}
    for _ in range(2):
        state = person.task()
        task = state["task"]
        shown = dict(task["workspace"])
        assert shown.pop("goal_radius") == pytest.approx(0.45)  # 0.045 of the shorter side
        assert shown == {"kind": "plane", "name": "square", "width": 10.0, "height": 10.0, "start": [5.0, 0.5],
                         "obstacles": SQUARE["obstacles"]}  # fmt: skip
        assert "grid" not in task and "target" not in task["workspace"]
        assert sorted(g["cell"] for g in task["goals"]) == [[3.0, 8.0], [7.0, 8.0]]
        seen[len(task["cells"][0])] = task["cells"]
        goal = Participant.shown_index_of(state, [3.0, 8.0])
        assert person.answer(state, goal=goal, confidence=6, response_time_ms=900).status_code == 200
    # half of the left path's 7.940 is 3.970 along it: 1.055 past the corner, on the way up
    left, timed = seen[2], seen[3]
    assert left[:2] == [[5.0, 0.5], [3.5, 3.0]] and left[2] == pytest.approx([3.39505, 4.04950], abs=1e-5)
    # the timed path's half time, 2 s, is a third of the way along its second leg
    assert timed[2] == pytest.approx([3.5 - 0.5 / 3, 3 + 5 / 3, 2.0])
    rows = export(app_client, "plane-prefix")["judgements"]
    assert all(set(ANALYSIS_COLUMNS) <= set(r) for r in rows)
    assert {(r["trajectory"], r["fraction_shown"], r["guess"], r["target"], r["confidence"]) for r in rows} == {
        (0, 0.5, 0, 0, 6), (1, 0.5, 0, 0, 6)
    }
    plane = Plane.from_dict(SQUARE)
    by_trajectory = {r["trajectory"]: r["model_target_probability"] for r in rows}
    # the model's belief where the agent was, computed here from the plane itself
    assert by_trajectory[0] == pytest.approx(plane.probabilities_at([left[2]])[0, 0], abs=1e-9)
    assert by_trajectory[1] == pytest.approx(plane.probabilities_at([timed[2][:2]])[0, 0], abs=1e-9)


def export(client, slug: str) -> dict:
    response = client.get(f"/api/v1/admin/studies/{slug}/export?format=json", headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def test_a_stop_task_plays_all_but_the_arrival_and_records_where_it_was_stopped(app_client):
    create(app_client, judgement("plane-stop", mode="stop", environment=WORKED,
                                 trajectories=[{"path": STRAIGHT}], tasks_per_participant=1))  # fmt: skip
    person = Participant(app_client, "plane-stop")
    state = person.task()
    cells = state["task"]["cells"]
    # the playback ends on the edge of the goal's disc (radius 0.45), not on the goal
    assert cells[0] == [5.0, 0.5] and math.dist(cells[-1], [3, 8]) == pytest.approx(0.45)
    played = math.dist(*cells) / math.dist(*STRAIGHT)
    response = person.answer(state, goal=0, fraction_shown=0.5, stop_time_ms=1800, response_time_ms=700)
    assert response.status_code == 200, response.text
    (row,) = export(app_client, "plane-stop")["judgements"]
    assert row["fraction_shown"] == pytest.approx(0.5 * played) and row["stop_time_ms"] == 1800
    (snippet,) = [s for s in export(app_client, "plane-stop")["snippets"] if s["kind"] == "judgement"]
    assert snippet["fraction"] == pytest.approx(played)
    panel = app_client.get("/api/v1/admin/studies/plane-stop/judgement", headers=ADMIN).json()
    (trajectory,) = panel["trajectories"]
    assert trajectory["model_legibility"] == pytest.approx(0.64059, abs=1e-5)  # docs/plane.md
    assert trajectory["prefixes"][0]["mean_fraction_shown"] == pytest.approx(0.5 * played)


def test_a_fraction_shown_out_of_range_is_refused_and_stores_nothing(app_client):
    create(app_client, judgement("plane-range", mode="stop", tasks_per_participant=1))
    person = Participant(app_client, "plane-range")
    state = person.task()
    refused = person.answer(state, goal=0, fraction_shown=1.5)
    assert refused.status_code == 422 and "fraction_shown" in refused.json()["message"]
    assert export(app_client, "plane-range")["responses"] == []


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"environment": {**SQUARE, "goals": [[5, 4], [7, 8]]}}, "environment", "goals[0]: point [5.0, 4.0] is inside obstacles[0]"),
        ({"environment": {**SQUARE, "obstacles": [[[1, 1], [3, 3], [3, 1], [1, 3]]]}}, "environment", "obstacles[0]: not a simple polygon"),
        ({"environment": {**SQUARE, "prior": [0.5, 0.6]}}, "environment", "prior: weights must sum to 1"),
        ({"trajectories": [{"path": [[5, 0.5], [5, 8]]}]}, "trajectories[0].path", "segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0"),
        ({"trajectories": [{"path": [[5, 0.5], [12, 3]]}]}, "trajectories[0].path", "leaves the rectangle [0, 10] x [0, 10]"),
        ({"trajectories": [{"path": [[5, 0.5, 0], [3.5, 3, 0]]}]}, "trajectories[0].path[0]", "times must start at 0 and increase"),
        ({"trajectories": [{"path": [[4, 0.5], [3, 8]]}]}, "trajectories[0].path[0]", "a path starts at the start [5.0, 0.5]"),
        ({"practice": [{"path": [[5, 0.5], [5, 8]], "goal": 1}]}, "practice[0].path", "crosses obstacle 0"),
        ({"animation_speed": 0}, "animation_speed", "greater than 0"),
    ],
)
def test_bad_plane_studies_are_refused_naming_the_field(app_client, change, field, words):
    response = app_client.post("/api/v1/admin/studies", json=judgement("plane-bad", **change), headers=ADMIN)
    assert response.status_code == 422, response.text
    named = {e["field"]: e["message"] for e in response.json()["errors"]}
    assert field in named and words in named[field], named
    assert app_client.get("/api/v1/admin/studies/plane-bad", headers=ADMIN).status_code == 404


def test_grid_tasks_keep_their_shape_and_record_the_fraction_of_their_steps(app_client):
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]
    create(app_client, {"kind": "judgement", "slug": "grid-stop", "mode": "stop", "trajectories": [{"path": path}],
                        "tasks_per_participant": 1})  # fmt: skip
    person = Participant(app_client, "grid-stop")
    state = person.task()
    task = state["task"]
    assert task["grid"] == {"kind": "grid", "rows": 9, "cols": 9, "walls": [], "start": [8, 4]}
    assert task["workspace"]["kind"] == "grid" and task["cells"] == path[:-1]  # the goal itself is not sent
    assert person.answer(state, goal=0, stop_step=3, stop_time_ms=900).status_code == 200
    (row,) = export(app_client, "grid-stop")["judgements"]
    assert row["fraction_shown"] == pytest.approx(3 / 9)
    assert row["model_target_probability"] == pytest.approx(
        json.loads(run_cli("score", "--env", "env1", "--path", json.dumps(path[:4]), "--json").stdout)["target_probability"][-1]
    )


CSV = "x,y,t\n5,0.5,0\n3.5,3,1.5\n3,8,4\n"


def test_the_import_route_reads_files_into_the_config_and_checks_it(app_client):
    config = {"kind": "judgement", "slug": "imported", "environment": SQUARE}
    body = {"config": config, "files": [{"name": "left.csv", "text": CSV}, {"name": "two.json", "text": json.dumps(
        {"trajectories": [{"label": "up", "path": LEFT}, [{"x": 5, "y": 0.5}, {"x": 7, "y": 1}, {"x": 7, "y": 8}]]})}]}  # fmt: skip
    response = app_client.post("/api/v1/admin/builder/trajectories", json=body, headers=ADMIN)
    assert response.status_code == 200, response.text
    got = response.json()
    assert got["trajectories"] == 3
    assert got["config"]["trajectories"] == [
        {"label": "left", "path": [[5, 0.5, 0], [3.5, 3, 1.5], [3, 8, 4]]},
        {"label": "up", "path": LEFT},
        {"label": "two 1", "path": [[5, 0.5], [7, 1], [7, 8]]},
    ]
    assert create(app_client, got["config"])["slug"] == "imported"
    bad_file = {**body, "files": [{"name": "broken.csv", "text": "x,y\n5,0.5\n3,eight\n"}]}
    refused = app_client.post("/api/v1/admin/builder/trajectories", json=bad_file, headers=ADMIN)
    assert refused.status_code == 422
    assert refused.json()["errors"] == [{"field": "files[0]", "message": "broken.csv: row 3: y: expected a number, got 'eight'"}]
    crossing = {**body, "files": [{"name": "through.json", "text": json.dumps([[5, 0.5], [5, 8]])}]}
    refused = app_client.post("/api/v1/admin/builder/trajectories", json=crossing, headers=ADMIN)
    assert refused.status_code == 422
    assert refused.json()["errors"][0] == {"field": "trajectories[0].path", "message": "segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0"}


def test_the_trajectories_command_writes_a_config_the_server_takes(tmp_path, app_client):
    config = tmp_path / "study.json"
    config.write_text(json.dumps({"kind": "judgement", "slug": "from-cli", "environment": SQUARE, "mode": "stop"}))
    (tmp_path / "left.csv").write_text(CSV)
    (tmp_path / "through.json").write_text(json.dumps([[5, 0.5], [5, 8]]))
    out = tmp_path / "with.json"
    done = run_cli("trajectories", str(tmp_path / "left.csv"), "--config", str(config), "--out", str(out))
    assert done.stdout == f"1 trajectories in {out}\n"
    written = json.loads(out.read_text())
    assert written["trajectories"] == [{"label": "left", "path": [[5, 0.5, 0], [3.5, 3, 1.5], [3, 8, 4]]}]
    assert create(app_client, written)["slug"] == "from-cli"
    refused = run_cli("trajectories", str(tmp_path / "left.csv"), str(tmp_path / "through.json"), "--config", str(config),
                      check=False)  # fmt: skip
    assert refused.returncode == 2 and refused.stdout == ""
    assert refused.stderr == (
        "legibility trajectories: error: trajectories[1].path: segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0\n"
    )


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = Server(f"sqlite:///{tmp_path_factory.mktemp('plane-bots') / 'study.sqlite'}", free_port())
    server.start()
    yield server
    server.stop()


@pytest.mark.parametrize("mode", ["stop", "prefix"])
def test_bots_answer_plane_studies(live, mode):
    slug = f"plane-bots-{mode}"
    paths = [{"label": "straight", "path": STRAIGHT}, {"label": "left", "path": [[5, 0.5], [2, 3], [3, 8]]}]
    config = judgement(slug, environment=WORKED, mode=mode, trajectories=paths, prefix_fractions=[0.3, 0.9])
    created = httpx.post(f"{live.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert created.status_code == 201, created.text
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", live.base, "--study", slug, "--participants", "12",
         "--rationality", "4", "--lapse", "0", "--not-pilot", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["statuses"] == {"done": 12} and summary["answered"] == 24 and summary["errors"] == 0
    archive = zipfile.ZipFile(io.BytesIO(httpx.get(f"{live.base}/api/v1/admin/studies/{slug}/export", headers=ADMIN).content))
    rows = list(csv_rows(archive.read("judgements.csv").decode()))
    assert len(rows) == 24
    fractions = {float(r["fraction_shown"]) for r in rows}
    if mode == "prefix":
        assert fractions == {0.3, 0.9}
    else:  # they stop once sure (a belief of 0.8), before the end
        assert all(0 < f < 0.97 for f in fractions) and len(fractions) > 1
    # Boltzmann bots of rationality 4 on the method's inference name the target mostly
    correct = sum(r["correct"] == "True" for r in rows)
    assert correct >= 16, rows


def csv_rows(text: str):
    import csv

    return csv.DictReader(io.StringIO(text))


def test_analyze_reports_a_plane_study_with_the_rationality_fitted_to_the_answers(live, tmp_path):
    """The env5 template as a researcher ships it, answered by 40 Boltzmann bots of rationality 2
    (prefix mode, so every answer is at a known fraction), then `legibility analyze`."""
    template = json.loads((ROOT / "server/studies/templates/env5_plane_judgement.json").read_text())
    config = {**template, "slug": "env5-analysed", "mode": "prefix", "prefix_fractions": [0.2, 0.4, 0.6],
              "tasks_per_participant": 3}  # fmt: skip
    assert httpx.post(f"{live.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30).status_code == 201
    done = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", live.base, "--study", "env5-analysed", "--participants",
         "40", "--rationality", "2", "--lapse", "0", "--not-pilot", "--seed", "5", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = tmp_path / "report"
    analysed = run_cli("analyze", "--db", live.url, "--study", "env5-analysed", "--out", str(out))
    assert json.loads(analysed.stdout)["studies"] == ["env5-analysed"]
    report = (out / "report.md").read_text()
    assert "## env5-analysed (judgement on a plane)" in report and "120 answers from 40 participants" in report
    pooled = next(csv_rows((out / "env5-analysed-plane" / "plane_rationality.csv").read_text()))
    # the report's 95 % fit is the fit of the stored answers (read here on their own) ...
    study = PlaneStudy.from_config(template)
    answers = plane_answers(read_study(live.url, "env5-analysed").tables["judgements"])
    own = fitted_rationality(answers, study).iloc[0]
    assert [float(pooled[k]) for k in ("rationality", "rationality_low", "rationality_high")] == pytest.approx(
        [own["rationality"], own["rationality_low"], own["rationality_high"]], rel=1e-6)
    assert float(pooled["log_likelihood"]) > float(pooled["uniform_log_likelihood"])
    # ... and the bots' own rationality lies in its 99.99 % interval: the bots answer in an order
    # the server decides, so the 95 % interval alone would miss 2 in one run out of twenty
    sure = fitted_rationality(answers, study, level=0.9999).iloc[0]
    assert sure["rationality_low"] <= 2.0 <= sure["rationality_high"], sure.to_dict()
    assert (out / "env5-analysed-plane" / "plane_accuracy.png").read_bytes()[:4] == b"\x89PNG"
    # the dashboard's download gives the same report, number for number
    download = httpx.get(f"{live.base}/api/v1/admin/studies/env5-analysed/export", headers=ADMIN, timeout=60)
    (tmp_path / "env5.zip").write_bytes(download.content)
    run_cli("analyze", "--export", str(tmp_path / "env5.zip"), "--out", str(tmp_path / "from-zip"))
    tables = sorted(p.relative_to(out) for p in out.rglob("*") if p.suffix in (".md", ".csv"))
    assert len(tables) > 3 and tables == sorted(
        p.relative_to(tmp_path / "from-zip") for p in (tmp_path / "from-zip").rglob("*") if p.suffix in (".md", ".csv"))
    for name in tables:
        assert (tmp_path / "from-zip" / name).read_text() == (out / name).read_text(), name
