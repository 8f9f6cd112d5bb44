"""Issue "The researcher's side: preview, build, screen and watch a study without reading JSON", the
server's part, each item the way a researcher meets it: over HTTP against a real `legibility serve`
(and `legibility bots` as a separate process). Drafts, preview links, launch, duplicates, the
Prolific links, screen-out, creation warnings, a 422 that names the closest field, pilot bots."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from sqlalchemy import select

from legibility.environment import PRESETS
from server.db import Database
from server.models import Snippet, Study
from tests.factories import ADMIN, ADMIN_TOKEN, ROOT, preview_ids
from tests.servers import Server, free_port

STUDIES = "/api/v1/admin/studies"
TASK = "/api/v1/participant/task"
TARGET = [2, 7]
PATHS = [
    [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]],
    [[8, 4], [8, 5], [8, 6], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
    [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
    [[8, 4], [7, 4], [6, 4], [6, 5], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
]
#: An attention check whose right answer is env1's goal 1 (the alternative).
CHECK = {"path": [[8, 4], [8, 3], [8, 2], [7, 2], [6, 2], [6, 1]], "goal": 1}
CHECK_GOAL = list(PRESETS["env1"].goals[1])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    path = tmp_path_factory.mktemp("researcher") / "study.sqlite"
    srv = Server(f"sqlite:///{path}", free_port(), env={"LEGIBILITY_PUBLIC_URL": "https://study.example.org"})
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def http(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.base, timeout=60) as client:
        yield client


def judgement(slug: str | None = None, **overrides: Any) -> dict[str, Any]:
    config: dict[str, Any] = {
        "kind": "judgement", "slug": slug or f"j-{uuid.uuid4().hex[:8]}", "environment": "env1",
        "trajectories": [{"label": f"t{i}", "path": p} for i, p in enumerate(PATHS[:3])],
        "prefix_fractions": [0.5], "tasks_per_participant": 3,
    }  # fmt: skip
    config.update(overrides)
    return config


def join(http: httpx.Client, slug: str, **body: Any) -> httpx.Response:
    return http.post(f"/api/v1/studies/{slug}/participants", json={"consent": True, **body})


def take_part(http: httpx.Client, token: str, *, right: bool = True) -> dict[str, Any]:
    """Answer every task (right or wrong) until the end; the done state."""
    headers = {"Authorization": f"Bearer {token}"}
    for _ in range(50):
        state = http.get(TASK, headers=headers).json()
        if state["status"] == "done":
            return state
        assert state["status"] == "task", state
        goals = state["task"]["goals"]
        # an attention check's right answer is its own goal (tests know which task is one)
        right_cell = CHECK_GOAL if state["task"]["cells"] == CHECK["path"] else TARGET
        target = next(g["index"] for g in goals if g["cell"] == right_cell)
        goal = target if right else next(g["index"] for g in goals if g["index"] != target)
        answer = {"response_id": uuid.uuid4().hex, "task_id": state["task"]["id"], "goal": goal}
        assert http.post("/api/v1/participant/responses", json=answer, headers=headers).status_code == 200
    raise AssertionError("no end")


def payments(http: httpx.Client, slug: str, **params: Any) -> list[dict[str, str]]:
    got = http.get(f"{STUDIES}/{slug}/payments", headers=ADMIN, params=params)
    assert got.status_code == 200, got.text
    return list(csv.DictReader(io.StringIO(got.text)))


def test_a_draft_refuses_joins_until_launched_and_takes_preview_participants_as_pilots(http):
    config = judgement()
    slug = config["slug"]
    created = http.post(f"{STUDIES}?draft=true", json=config, headers=ADMIN)
    assert created.status_code == 201 and created.json()["status"] == "draft", created.text
    refused = join(http, slug, PROLIFIC_PID="someone")
    assert refused.status_code == 409 and refused.json()["error"] == "not_started"
    assert "not started" in refused.json()["message"]

    link = http.post(f"{STUDIES}/{slug}/preview", headers=ADMIN).json()["url"]
    assert link.startswith(f"https://study.example.org/s/{slug}?")
    ids = {k: v[0] for k, v in parse_qs(urlsplit(link).query).items()}
    assert ids["PROLIFIC_PID"].startswith("preview-") and ids["STUDY_ID"] == "preview" and ids["SESSION_ID"]
    joined = join(http, slug, **ids)
    assert joined.status_code == 200, joined.text
    assert take_part(http, joined.json()["token"])["outcome"] == "completed"
    # a forged or altered preview token is refused: nobody marks themselves a pilot
    forged = join(http, slug, **{**ids, "PROLIFIC_PID": "x", "preview": ids["preview"][:-4] + "0000"})
    assert forged.status_code == 403 and forged.json()["error"] == "invalid_preview"
    other = judgement()
    assert http.post(f"{STUDIES}?draft=true", json=other, headers=ADMIN).status_code == 201
    assert join(http, other["slug"], **{**ids, "PROLIFIC_PID": "y"}).status_code == 403  # another study's link

    # the preview participant is a pilot: not in the default export or payments, shown on request
    assert payments(http, slug) == []
    rows = payments(http, slug, include_pilot="true")
    assert [(r["external_id"], r["pilot"], r["outcome"]) for r in rows] == [(ids["PROLIFIC_PID"], "True", "completed")]
    tables = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN, params={"format": "json"}).json()
    assert tables["participants"] == [] and tables["responses"] == []
    tables = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN,
                      params={"format": "json", "include_pilot": "true"}).json()  # fmt: skip
    assert [p["pilot"] for p in tables["participants"]] == [True]
    assert {r["pilot"] for r in tables["responses"]} == {True}

    launched = http.post(f"{STUDIES}/{slug}/launch", headers=ADMIN)
    assert launched.status_code == 200 and launched.json()["status"] == "active"
    assert http.post(f"{STUDIES}/{slug}/launch", headers=ADMIN).status_code == 409
    person = join(http, slug, PROLIFIC_PID="a-real-person")
    assert person.status_code == 200
    take_part(http, person.json()["token"])
    assert [r["external_id"] for r in payments(http, slug)] == ["a-real-person"]
    # an active study can still be previewed; that participant is a pilot too
    assert join(http, slug, **preview_ids(http, slug)).status_code == 200
    assert [r["pilot"] for r in payments(http, slug, include_pilot="true")] == ["True", "False", "True"]


def test_a_drafts_config_is_replaced_until_launch_then_duplicated(http):
    config = judgement(tasks_per_participant=3)
    slug = config["slug"]
    assert http.post(f"{STUDIES}?draft=true", json=config, headers=ADMIN).status_code == 201
    code = http.get(f"{STUDIES}/{slug}", headers=ADMIN).json()["completion_code"]
    pilot = join(http, slug, **preview_ids(http, slug))
    assert pilot.status_code == 200

    # validated as at creation: an invalid config changes nothing
    bad = http.put(f"{STUDIES}/{slug}/config", json={**config, "prefix_fractions": [2]}, headers=ADMIN)
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"].startswith("prefix_fractions")
    replaced = http.put(
        f"{STUDIES}/{slug}/config",
        json={**config, "trajectories": [{"path": p} for p in PATHS], "tasks_per_participant": 4},
        headers=ADMIN,
    )
    assert replaced.status_code == 200, replaced.text
    assert replaced.json()["status"] == "draft" and replaced.json()["completion_code"] == code
    stored = http.get(f"{STUDIES}/{slug}/config", headers=ADMIN).json()
    assert stored["tasks_per_participant"] == 4 and len(stored["trajectories"]) == 4
    # rebuilt: four trajectories' snippets now, and the preview participant of the old design is gone
    progress = http.get(f"{STUDIES}/{slug}", headers=ADMIN).json()
    assert progress["snippets"] == {"open": 4} and progress["joined"] == 0
    again = join(http, slug, **preview_ids(http, slug))
    assert take_part(http, again.json()["token"])["progress"]["total"] == 4

    assert http.post(f"{STUDIES}/{slug}/launch", headers=ADMIN).status_code == 200
    refused = http.put(f"{STUDIES}/{slug}/config", json=config, headers=ADMIN)
    assert refused.status_code == 409 and refused.json()["error"] == "launched"
    assert refused.json()["message"] == "a launched study's design cannot change; duplicate it as a draft"

    first = http.post(f"{STUDIES}/{slug}/duplicate", headers=ADMIN)
    assert first.status_code == 201 and first.json()["slug"] == f"{slug}-v2" and first.json()["status"] == "draft"
    second = http.post(f"{STUDIES}/{slug}-v2/duplicate", headers=ADMIN)
    assert second.json()["slug"] == f"{slug}-v3"
    named = http.post(f"{STUDIES}/{slug}/duplicate", json={"slug": f"{slug}-pilot"}, headers=ADMIN)
    assert named.status_code == 201 and named.json()["slug"] == f"{slug}-pilot"
    copy = http.get(f"{STUDIES}/{slug}-v2/config", headers=ADMIN).json()
    assert copy["tasks_per_participant"] == 4 and copy["slug"] == f"{slug}-v2"
    taken = http.post(f"{STUDIES}/{slug}/duplicate", json={"slug": slug}, headers=ADMIN)
    assert taken.status_code == 409 and taken.json()["error"] == "slug_taken"


def test_the_progress_carries_the_participant_and_prolific_links(http):
    config = judgement()
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    links = http.get(f"{STUDIES}/{config['slug']}", headers=ADMIN).json()["links"]
    link = f"https://study.example.org/s/{config['slug']}"
    assert links == {
        "participant": link,
        "prolific": link + "?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}",
    }


def test_the_public_view_says_whether_an_external_id_is_required(http):
    prolific = judgement(completion_url="https://app.prolific.com/submissions/complete?cc={code}")
    plain = judgement()
    for config in (prolific, plain):
        assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    assert http.get(f"/api/v1/studies/{prolific['slug']}").json()["external_id_required"] is True
    assert http.get(f"/api/v1/studies/{plain['slug']}").json()["external_id_required"] is False


def screening(**checks: Any) -> dict[str, Any]:
    return judgement(
        trajectories=[{"path": p} for p in PATHS], tasks_per_participant=4,
        attention_checks={"items": [CHECK, CHECK], "every": 1, "max_failures": 1, **checks},
        completion_url="https://app.prolific.com/submissions/complete?cc={code}", completion_code="DONE1",
        screen_out_url="https://app.prolific.com/submissions/complete?cc={code}", screen_out_code="SCREENED",
    )  # fmt: skip


def test_a_screened_out_participant_ends_with_the_screen_out_code(http):
    config = screening()
    slug = config["slug"]
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    passing = join(http, slug, PROLIFIC_PID="careful").json()["token"]
    done = take_part(http, passing, right=True)
    assert (done["outcome"], done["completion_code"]) == ("completed", "DONE1")
    failing = join(http, slug, PROLIFIC_PID="careless").json()["token"]
    done = take_part(http, failing, right=False)
    assert done["status"] == "done" and done["outcome"] == "screened_out"
    assert done["completion_code"] == "SCREENED"
    assert done["redirect_url"] == "https://app.prolific.com/submissions/complete?cc=SCREENED"
    # without end_on_exclusion they did every task all the same
    assert done["progress"]["done"] == 4 + 2
    outcomes = {r["external_id"]: r["outcome"] for r in payments(http, slug)}
    assert outcomes == {"careful": "completed", "careless": "screened_out"}
    listed = next(s for s in http.get(STUDIES, headers=ADMIN).json() if s["slug"] == slug)
    assert (listed["screened_out"], listed["participants"], listed["pilots"]) == (1, 2, 0)
    # a pilot screened out (the researcher trying the check) is counted as a pilot, not a screen-out
    pilot = join(http, slug, **preview_ids(http, slug)).json()["token"]
    assert take_part(http, pilot, right=False)["outcome"] == "screened_out"
    listed = next(s for s in http.get(STUDIES, headers=ADMIN).json() if s["slug"] == slug)
    assert (listed["screened_out"], listed["participants"], listed["pilots"]) == (1, 3, 1)
    assert sum(r["outcome"] == "screened_out" for r in payments(http, slug)) == listed["screened_out"]


def test_end_on_exclusion_ends_at_once(http):
    config = screening(end_on_exclusion=True)
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    token = join(http, config["slug"], PROLIFIC_PID="careless").json()["token"]
    done = take_part(http, token, right=False)
    # one task, then the failed check: done at once, with the screen-out code
    assert (done["outcome"], done["completion_code"], done["progress"]["done"]) == ("screened_out", "SCREENED", 2)


def test_the_screen_out_url_is_validated_as_the_completion_url_is(http):
    bad = http.post(STUDIES, json=judgement(screen_out_url="https://app.prolific.com/submissions/complete"),
                    headers=ADMIN)  # fmt: skip
    assert bad.status_code == 422
    assert bad.json()["errors"][0]["field"] == "screen_out_url" and "{code}" in bad.json()["message"]
    assert http.post(STUDIES, json=judgement(screen_out_url="ftp://x"), headers=ADMIN).status_code == 422


def test_creation_warns_when_participants_get_fewer_tasks_than_asked(http):
    created = http.post(STUDIES, json=judgement(tasks_per_participant=6), headers=ADMIN)
    assert created.status_code == 201
    assert created.json()["warnings"] == [
        "tasks_per_participant: each participant will get 3 tasks, not 6: 3 trajectories x 1 length each "
        "(a participant sees each trajectory once)"
    ]
    # and it is true: a participant is done after 3
    config = judgement(tasks_per_participant=6, prefix_fractions=[0.3, 0.6])
    warned = http.post(STUDIES, json=config, headers=ADMIN).json()["warnings"]
    assert warned[0].startswith("tasks_per_participant: each participant will get 3 tasks, not 6")
    token = join(http, config["slug"], PROLIFIC_PID="p").json()["token"]
    assert take_part(http, token)["progress"]["done"] == 3
    assert http.post(STUDIES, json=judgement(), headers=ADMIN).json()["warnings"] == []
    checks = {"items": [CHECK], "every": 3}
    unseen = http.post(STUDIES, json=judgement(attention_checks=checks), headers=ADMIN).json()["warnings"]
    assert unseen == ["attention_checks: each participant will see no attention check: one comes after every "
                      "3 tasks, none after the last of their 3 tasks"]  # fmt: skip


def test_an_unknown_field_names_the_closest_known_one(http):
    config = judgement()
    config["prefix_fraction"] = config.pop("prefix_fractions")
    config["trajectories"][0]["lable"] = "x"
    config["attention_checks"] = {"items": [{**CHECK, "gaol": 1}], "evry": 2}
    refused = http.post(STUDIES, json=config, headers=ADMIN)
    assert refused.status_code == 422
    messages = {e["field"]: e["message"] for e in refused.json()["errors"]}
    assert messages["prefix_fraction"] == "Extra inputs are not permitted; did you mean prefix_fractions?"
    assert messages["trajectories[0].lable"].endswith("; did you mean label?")
    assert messages["attention_checks.evry"].endswith("; did you mean every?")
    assert messages["attention_checks.items[0].gaol"].endswith("; did you mean goal?")
    one = http.post(STUDIES, json={**judgement(), "prefix_fraction": [0.5]}, headers=ADMIN).json()
    assert one["message"] == "prefix_fraction: Extra inputs are not permitted; did you mean prefix_fractions?"
    far = http.post(STUDIES, json={**judgement(), "zzzz": 1}, headers=ADMIN).json()
    assert far["message"] == "zzzz: Extra inputs are not permitted"


def test_pause_and_resume_refuse_a_draft(http):
    config = judgement()
    assert http.post(f"{STUDIES}?draft=true", json=config, headers=ADMIN).status_code == 201
    for action in ("pause", "resume"):
        refused = http.post(f"{STUDIES}/{config['slug']}/{action}", headers=ADMIN)
        assert refused.status_code == 409 and refused.json()["error"] == "not_launched"


def bots(server: Server, slug: str, *extra: str, env: dict[str, str], cwd: Any) -> subprocess.CompletedProcess:
    """`legibility bots` as a researcher runs it (``cwd``: where no data/admin_token lies)."""
    return subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", server.base, "--study", slug, "--participants", "2",
         "--json", *extra],
        cwd=cwd, capture_output=True, text=True, timeout=300, env={**env, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip


def test_bots_are_pilots_unless_not_pilot(server, http, tmp_path):
    config = judgement()
    slug = config["slug"]
    assert http.post(f"{STUDIES}?draft=true", json=config, headers=ADMIN).status_code == 201
    clean = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    without = bots(server, slug, env=clean, cwd=tmp_path)
    assert without.returncode != 0 and "--not-pilot" in without.stderr
    pilots = bots(server, slug, "--admin-token", ADMIN_TOKEN, env=clean, cwd=tmp_path)
    assert pilots.returncode == 0, pilots.stderr
    assert '"done": 2' in pilots.stdout  # they took part in the draft, through preview links
    assert payments(http, slug) == []
    assert [r["pilot"] for r in payments(http, slug, include_pilot="true")] == ["True", "True"]
    archive = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN, params={"include_pilot": "true"})
    with zipfile.ZipFile(io.BytesIO(archive.content)) as z:
        rows = list(csv.DictReader(io.StringIO(z.read("participants.csv").decode())))
    assert [r["pilot"] for r in rows] == ["True", "True"]

    assert http.post(f"{STUDIES}/{slug}/launch", headers=ADMIN).status_code == 200
    real = bots(server, slug, "--not-pilot", env=clean, cwd=tmp_path)
    assert real.returncode == 0, real.stderr
    assert [r["pilot"] for r in payments(http, slug)] == ["False", "False"]


def _runs(http: httpx.Client, slug: str) -> list[tuple[int, int]]:
    """Each human run's (steps_trained, episode), from the progress the dashboard shows."""
    progress = http.get(f"{STUDIES}/{slug}", headers=ADMIN).json()
    return [(r["steps_trained"], r["episode"]) for r in progress["runs"] if r["observer"] == "human"]


def _answer_all(http: httpx.Client, token: str, *, limit: int = 6) -> int:
    """Answer up to ``limit`` tasks (goal 0); how many were answered."""
    headers = {"Authorization": f"Bearer {token}"}
    answered = 0
    for _ in range(limit):
        state = http.get(TASK, headers=headers).json()
        if state["status"] != "task":
            break
        answer = {"response_id": uuid.uuid4().hex, "task_id": state["task"]["id"], "goal": 0}
        assert http.post("/api/v1/participant/responses", json=answer, headers=headers).status_code == 200
        answered += 1
    return answered


@pytest.mark.parametrize("status", ["draft", "active"])
def test_pilot_guesses_never_train_a_learner_of_a_study_that_is_not_a_pilot(http, status):
    from tests.factories import learning_config

    slug = f"l-{uuid.uuid4().hex[:8]}"
    config = learning_config(slug, conditions=[{"observer": "human", "runs": 2}], human_feedback={"judged_episodes": "all"})
    created = http.post(f"{STUDIES}?draft=true" if status == "draft" else STUDIES, json=config, headers=ADMIN)
    assert created.status_code == 201, created.text
    before = _runs(http, slug)

    pilot = join(http, slug, **preview_ids(http, slug)).json()
    assert _answer_all(http, pilot["token"]) == 2  # each run's waiting snippet once, then a wait
    assert _runs(http, slug) == before  # the learners are as the real participants will find them
    tables = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN,
                      params={"format": "json", "include_pilot": "true"}).json()  # fmt: skip
    assert [(r["pilot"], r["counted"]) for r in tables["responses"]] == [(True, False)] * 2
    assert tables["feedback"] == [] or all(f["source"] != "participant" for f in tables["feedback"])

    if status == "draft":
        assert http.post(f"{STUDIES}/{slug}/launch", headers=ADMIN).status_code == 200
        assert _runs(http, slug) == before
    real = join(http, slug, PROLIFIC_PID=f"real-{uuid.uuid4().hex[:6]}").json()
    assert _answer_all(http, real["token"], limit=1) == 1
    assert _runs(http, slug) != before  # a real participant's guess trains at once


def test_in_a_pilot_study_the_pilots_guesses_train(http):
    from tests.factories import learning_config

    slug = f"l-{uuid.uuid4().hex[:8]}"
    config = learning_config(slug, conditions=[{"observer": "human", "runs": 2}], pilot=True,
                             human_feedback={"judged_episodes": "all"})  # fmt: skip
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    before = _runs(http, slug)
    pilot = join(http, slug, PROLIFIC_PID="colleague-1").json()
    assert _answer_all(http, pilot["token"], limit=1) == 1
    assert _runs(http, slug) != before
    tables = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN,
                      params={"format": "json", "include_pilot": "true"}).json()  # fmt: skip
    assert [(r["pilot"], r["counted"]) for r in tables["responses"]] == [(True, True)]


# ------------------------------------------------------------------ shown_goals (issue 26, part 2)
ENV2_PATHS = PATHS[:2]  # env2 is env1 with a third goal, (0, 4)


def shown_goals_study(**overrides: Any) -> dict[str, Any]:
    return judgement(environment="env2", trajectories=[{"label": f"t{i}", "path": p} for i, p in enumerate(ENV2_PATHS)],
                     tasks_per_participant=2, **overrides)  # fmt: skip


@pytest.mark.parametrize(
    ("shown", "message"),
    [
        ([[0, 3]], "shown_goals[0]: no goal 3 in the environment"),
        ([[0, 1], [1, 2]], "shown_goals[1]: must show goal 0"),
        ([[0, 1], [1, 0]], "shown_goals[1]: the same set as an earlier one"),
        ([[0, 0]], "shown_goals[0]: a goal is named twice"),
    ],
)
def test_shown_goals_that_cannot_work_are_refused_with_the_set_named(http, shown, message):
    refused = http.post(STUDIES, json=shown_goals_study(shown_goals=shown), headers=ADMIN)
    assert refused.status_code == 422, refused.text
    assert message in refused.text


def test_each_participant_sees_one_set_of_goals_in_turn_and_the_export_says_which(server, http):
    config = shown_goals_study(shown_goals=[[0, 1], [0, 2], [0, 1, 2]])
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    goals = [tuple(g) for g in PRESETS["env2"].goals]
    seen_by: dict[str, set[int]] = {}
    for n in range(6):
        joined = join(http, config["slug"], PROLIFIC_PID=f"shown-{n}-{uuid.uuid4().hex[:4]}").json()
        headers = {"Authorization": f"Bearer {joined['token']}"}
        task = http.get(TASK, headers=headers).json()["task"]
        shown = {goals.index(tuple(g["cell"])) for g in task["goals"]}
        assert shown == [{0, 1}, {0, 2}, {0, 1, 2}][n % 3]  # the sets in turn
        seen_by[joined["participant_id"]] = shown
        # a goal index past the ones shown is refused, naming how many were shown
        bad = http.post("/api/v1/participant/responses", headers=headers,
                        json={"response_id": uuid.uuid4().hex, "task_id": task["id"], "goal": len(shown)})  # fmt: skip
        assert bad.status_code == 422 and "goals shown" in bad.text
        assert bad.json()["errors"] == [{"field": "goal", "message": f"{len(shown)} is not one of the {len(shown)} goals shown"}]
        last = max(task["goals"], key=lambda g: goals.index(tuple(g["cell"])))  # goal 1 or 2: never the target
        answer = {"response_id": uuid.uuid4().hex, "task_id": task["id"], "goal": last["index"]}
        assert http.post("/api/v1/participant/responses", json=answer, headers=headers).status_code == 200
    tables = http.get(f"{STUDIES}/{config['slug']}/export", headers=ADMIN, params={"format": "json"}).json()
    assert {p["participant"]: set(json.loads(p["shown_goals"])) for p in tables["participants"]} == seen_by
    for response in tables["responses"]:
        assert response["goal"] == max(seen_by[response["participant"]])  # stored as the environment's goal

    # the analysis reads each guess with an observer who knows the goals its participant saw
    from analysis.data import load_study
    from analysis.models import predicted
    from legibility.inference import goal_probabilities, known_environment

    data = load_study(server.url, config["slug"])
    env = PRESETS["env2"]
    p = predicted(data.guesses, "Q-OBS-P")
    for row, guess in enumerate(data.guesses.itertuples(index=False)):
        seen = sorted(seen_by[guess.participant])
        assert json.loads(guess.shown_goals) == seen
        prefix = [tuple(c) for c in json.loads(guess.prefix)]
        expected = goal_probabilities(known_environment(env, seen), prefix)[-1]
        assert p[row][seen] == pytest.approx(expected, abs=1e-12)
        assert all(p[row][g] == 0 for g in range(env.n_goals) if g not in seen)


def test_a_max_failures_no_participant_can_reach_is_a_warning_at_creation_and_in_the_builder(http):
    # 3 tasks, a check after every 2: each participant sees the one check, so 2 failures never happen
    config = judgement(attention_checks={"items": [CHECK], "every": 2, "max_failures": 2})
    expected = ("attention_checks.max_failures: 2, but each participant sees only 1 attention check (each check is "
                "shown once), so nobody is excluded or screened out: lower max_failures or add checks")  # fmt: skip
    checked = http.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN)
    assert checked.status_code == 200, checked.text
    assert {"field": "attention_checks.max_failures", "message": expected.split(": ", 1)[1]} in checked.json()["warnings"]
    created = http.post(STUDIES, json=config, headers=ADMIN)
    assert created.status_code == 201 and created.json()["warnings"] == [expected]
    # and it is true: failing the one check leaves the participant in, to the end (3 tasks and the check)
    token = join(http, config["slug"], PROLIFIC_PID="never-out").json()["token"]
    assert take_part(http, token, right=False)["progress"]["done"] == 4
    assert payments(http, config["slug"])[0]["outcome"] == "completed"
    reachable = judgement(attention_checks={"items": [CHECK], "every": 2, "max_failures": 1})
    assert http.post(STUDIES, json=reachable, headers=ADMIN).json()["warnings"] == []


def test_the_builder_warns_of_fewer_tasks_before_anything_is_saved(http):
    config = judgement(tasks_per_participant=6)
    warnings = http.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN).json()["warnings"]
    created = http.post(STUDIES, json=config, headers=ADMIN).json()["warnings"]
    # the same words as creation's, before the study exists
    assert [f"{w['field']}: {w['message']}" for w in warnings if w["field"] == "tasks_per_participant"] == created


def test_every_placeholder_left_in_a_text_is_named_in_one_warning(http):
    config = judgement(consent_text="Run by [your name] ([contact e-mail]); write to [contact e-mail].")
    warnings = http.post("/api/v1/admin/builder/validate", json=config, headers=ADMIN).json()["warnings"]
    assert {"field": "consent_text",
            "message": "the template's [your name], [contact e-mail] are still to be filled in"} in warnings  # fmt: skip
    # creating it says so too (a script's study as the builder's), and the builder after saving
    created = http.post(STUDIES, json=config, headers=ADMIN).json()["warnings"]
    assert created == ["consent_text: the template's [your name], [contact e-mail] are still to be filled in"]


def test_pilots_hold_no_quota_place_and_the_judgement_panel_leaves_them_out(http):
    config = judgement(participant_quota=1)
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    slug = config["slug"]
    for _ in range(2):  # two pilots try the study through preview links, to the end
        pilot = join(http, slug, **preview_ids(http, slug))
        assert pilot.status_code == 200, pilot.text
        take_part(http, pilot.json()["token"])
    # the one real place is still free
    real = join(http, slug, PROLIFIC_PID="the-real-one")
    assert real.status_code == 200, real.text
    take_part(http, real.json()["token"])
    assert join(http, slug, PROLIFIC_PID="one-too-many").json()["error"] == "study_full"
    panel = http.get(f"{STUDIES}/{slug}/judgement", headers=ADMIN).json()
    assert (panel["joined"], panel["completed"], panel["pilots"]) == (1, 1, 2)
    assert sum(p["guesses"] for t in panel["trajectories"] for p in t["prefixes"]) == 3  # the real one's tasks
    # a pilot study's participants are all pilots, and they do fill it
    pilot_study = judgement(participant_quota=1, pilot=True)
    assert http.post(STUDIES, json=pilot_study, headers=ADMIN).status_code == 201
    take_part(http, join(http, pilot_study["slug"], PROLIFIC_PID="a").json()["token"])
    assert join(http, pilot_study["slug"], PROLIFIC_PID="b").json()["error"] == "study_full"


def test_pilots_take_their_turns_of_shown_goals_apart_from_the_real_participants(http):
    config = shown_goals_study(shown_goals=[[0, 1], [0, 2]])
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    goals = [tuple(g) for g in PRESETS["env2"].goals]

    def seen(joined: dict) -> set[int]:
        task = http.get(TASK, headers={"Authorization": f"Bearer {joined['token']}"}).json()["task"]
        return {goals.index(tuple(g["cell"])) for g in task["goals"]}

    real = [join(http, config["slug"], PROLIFIC_PID=f"r{n}-{uuid.uuid4().hex[:4]}").json() for n in range(1)]
    pilot = join(http, config["slug"], **preview_ids(http, config["slug"])).json()
    real.append(join(http, config["slug"], PROLIFIC_PID=f"r1-{uuid.uuid4().hex[:4]}").json())
    assert [seen(p) for p in real] == [{0, 1}, {0, 2}]  # the pilot between them shifts nothing
    assert seen(pilot) == {0, 1}  # the pilots' own turn


def test_a_pilot_funds_no_query_of_a_learned_condition(http, server):
    slug = f"l-{uuid.uuid4().hex[:8]}"
    config = {
        "kind": "learning", "slug": slug, "environment": "env1", "episodes": 20, "seed": 3, "tasks_per_participant": 5,
        "conditions": [{"observer": "human", "runs": 3, "strategy": "learned", "guess_budget": 6}],
        "human_feedback": {"round_guesses": 3, "guesses_per_query": 3},
    }  # fmt: skip
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    # The worker's first round publishes its queries, for anyone, a fraction of a second after
    # the study is created; a pilot who has answered those it may see is offered no query of
    # its own, which real participants' guesses would fund (offer_query, one guess each).
    export = {"format": "json", "include_pilot": "true"}
    deadline = time.monotonic() + 60
    while not http.get(f"{STUDIES}/{slug}/export", headers=ADMIN, params=export).json()["snippets"]:
        assert time.monotonic() < deadline, "the worker published no query"
        time.sleep(0.05)
    pilot = join(http, slug, **preview_ids(http, slug)).json()
    headers = {"Authorization": f"Bearer {pilot['token']}"}
    for _ in range(20):
        state = http.get(TASK, headers=headers).json()
        if state["status"] != "task":
            break
        answer = {"response_id": uuid.uuid4().hex, "task_id": state["task"]["id"], "goal": state["task"]["goals"][0]["index"]}
        assert http.post("/api/v1/participant/responses", json=answer, headers=headers).status_code == 200
    assert state["status"] != "task", state
    db = Database(server.url)
    with db.read() as session:
        study_id = session.scalar(select(Study.id).where(Study.slug == slug))
        needed = session.scalars(select(Snippet.guesses_needed).where(Snippet.study_id == study_id)).all()
    db.dispose()
    assert all(n == 3 for n in needed), needed  # the rounds' queries (guesses_per_query) alone
