"""Issue 9, the server side: nobody in another's place, every answer kept, bad input refused
with a clear 4xx and nothing written, exports and headers safe. SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
import time
import uuid
import zipfile

import pytest
from sqlalchemy import func, select, text

from server.models import Feedback, Identity, Participant, ParticipantToken, Response, Snippet
from tests.factories import ADMIN, create, learning_config
from tests.factories import Participant as Person

JOIN = "/api/v1/studies/study/participants"


def db_of(client):
    return client.app.state.db


def row_counts(client) -> dict[str, int]:
    with db_of(client).transaction() as session:
        return {
            table: session.execute(text(f"SELECT count(*) FROM {table}")).scalar_one()
            for table in ("participants", "participant_tokens", "identities", "responses", "refusal_counts",
                          "questionnaire_answers", "studies")
        }  # fmt: skip


def send(client, url: str, body, headers: dict[str, str] | None = None):
    """POST ``body`` as JSON with non-ASCII escaped (a lone surrogate travels as \\udfff)."""
    return client.post(url, content=json.dumps(body), headers={"Content-Type": "application/json", **(headers or {})})


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


# ---------------------------------------------------------------- 4 identity
def test_knowing_a_prolific_pid_gives_no_access_to_that_participation(app_client):
    create(app_client, learning_config())
    victim = Person(app_client, "study", pid="VICTIM", session_id="S-victim")
    victim.answer_target(victim.task())
    before = row_counts(app_client)
    for body in (
        {"consent": True, "PROLIFIC_PID": "VICTIM"},
        {"consent": True, "PROLIFIC_PID": "VICTIM", "SESSION_ID": "S-guess"},
        {"consent": True, "PROLIFIC_PID": "VICTIM", "STUDY_ID": "x", "SESSION_ID": "S-guess"},
    ):
        for headers in ({}, bearer("not-a-token"), ADMIN):
            refused = app_client.post(JOIN, json=body, headers=headers)
            assert refused.status_code == 409, refused.text
            assert refused.json()["error"] == "attempt_mismatch" and "token" not in refused.json()
    assert row_counts(app_client) == before  # nothing changed
    assert victim.task()["status"] == "task"  # the victim's token still works
    # withdrawing needs a token of one's own: nobody withdraws the victim by their id
    assert app_client.post("/api/v1/participant/withdraw").status_code == 401
    assert app_client.post("/api/v1/participant/withdraw", headers=bearer("x" * 43)).status_code == 401
    assert victim.task()["status"] == "task"


def test_a_token_of_another_participation_proves_nothing(app_client):
    create(app_client, learning_config())
    Person(app_client, "study", pid="A", session_id="SA")
    other = Person(app_client, "study", pid="B", session_id="SB")
    refused = app_client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "A"}, headers=other.headers)
    assert refused.status_code == 409 and refused.json()["error"] == "attempt_mismatch"


def test_a_first_join_without_session_id_resumes_only_with_its_token(app_client):
    create(app_client, learning_config())
    first = Person(app_client, "study", pid="NOSESSION")
    assert app_client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "NOSESSION"}).status_code == 409
    resumed = app_client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "NOSESSION"}, headers=first.headers)
    assert resumed.status_code == 200 and resumed.json()["resumed"] is True
    second = {"Authorization": f"Bearer {resumed.json()['token']}"}
    # two devices, two tokens, both answer
    task_1, task_2 = first.task(), app_client.get("/api/v1/participant/task", headers=second).json()
    assert task_1["task"]["id"] == task_2["task"]["id"]  # the same participation, the same lease
    assert first.answer(task_1).status_code == 200
    assert app_client.get("/api/v1/participant/task", headers=second).json()["status"] == "task"
    with db_of(app_client).transaction() as session:
        assert session.scalar(select(func.count()).select_from(ParticipantToken)) == 2
        assert session.scalar(select(func.count()).select_from(Participant)) == 1


def test_after_withdrawal_no_device_can_answer_or_resume(app_client):
    create(app_client, learning_config())
    one = Person(app_client, "study", pid="W", session_id="SW")
    two = Person(app_client, "study", pid="W", session_id="SW")
    task = two.task()
    assert app_client.post("/api/v1/participant/withdraw", headers=one.headers).json()["status"] == "withdrawn"
    late = two.answer(task)
    assert late.status_code == 410 and late.json()["error"] == "withdrawn"
    again = app_client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "W", "SESSION_ID": "SW"})
    assert again.status_code == 410 and again.json()["error"] == "withdrawn"


# ---------------------------------------------------------------- 5 quota
def test_a_prolific_study_requires_the_external_id_by_default(app_client):
    prolific = "https://app.prolific.com/submissions/complete?cc={code}"
    create(app_client, learning_config(completion_url=prolific))
    before = row_counts(app_client)
    anonymous = app_client.post(JOIN, json={"consent": True})
    assert anonymous.status_code == 422 and anonymous.json()["error"] == "external_id_required"
    assert "PROLIFIC_PID" in anonymous.json()["message"]
    assert row_counts(app_client) == before
    assert Person(app_client, "study").joined["status"] == "joined"
    create(app_client, learning_config(slug="open", completion_url=prolific, require_external_id=False))
    assert app_client.post("/api/v1/studies/open/participants", json={"consent": True}).status_code == 200
    create(app_client, learning_config(slug="strict", require_external_id=True))
    assert app_client.post("/api/v1/studies/strict/participants", json={"consent": True}).status_code == 422


def test_quota_slots_are_held_only_by_participants_who_work(app_client):
    create(app_client, learning_config(participant_quota=2, conditions=[{"observer": "human", "runs": 2}],
                                       human_feedback={"judged_episodes": [0], "lease_seconds": 2}))  # fmt: skip
    worker = Person(app_client, "study")
    assert worker.answer(worker.task()).status_code == 200  # answered: holds a slot for good
    assert app_client.post(JOIN, json={"consent": True}).status_code == 200  # idle, within the lease
    full = app_client.post(JOIN, json={"consent": True})
    assert full.status_code == 409 and full.json()["error"] == "study_full"
    time.sleep(2.1)  # the idle join answered nothing within the lease: its slot is free
    assert app_client.post(JOIN, json={"consent": True}).status_code == 200
    assert app_client.post(JOIN, json={"consent": True}).json()["error"] == "study_full"
    # a withdrawn participant frees theirs at once
    assert app_client.post("/api/v1/participant/withdraw", headers=worker.headers).status_code == 200
    assert app_client.post(JOIN, json={"consent": True}).status_code == 200


# ---------------------------------------------------------------- 8 withdrawal
def test_a_guess_withdrawn_before_its_snippet_resolved_trains_nothing(app_client):
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 1}],
                                       human_feedback={"judged_episodes": [0], "guesses_per_snippet": 2}))  # fmt: skip
    w, o, third = Person(app_client, "study"), Person(app_client, "study"), Person(app_client, "study")
    first = w.task()
    assert w.answer_target(first).status_code == 200
    assert app_client.post("/api/v1/participant/withdraw", headers=w.headers).json()["deleted_responses"] == 1
    assert o.answer(o.task(), goal=1 - o.shown_index_of(o.task(), [2, 7])).status_code == 200
    with db_of(app_client).transaction() as session:
        snippet = session.scalars(select(Snippet).where(Snippet.kind == "learning").order_by(Snippet.id)).first()
        assert (snippet.status, snippet.guesses) == ("open", 1)  # W's guess is gone: it waits for another
        assert session.scalars(select(Feedback).where(Feedback.source == "participant")).all() == []
    assert third.answer_target(third.task()).status_code == 200
    with db_of(app_client).transaction() as session:
        snippet = session.get(Snippet, snippet.id)
        assert (snippet.status, snippet.guesses, snippet.o_hat) == ("resolved", 2, 0.5)  # O and the third
        row = session.scalars(select(Feedback).where(Feedback.snippet_id == snippet.id)).one()
        assert (row.guesses, row.withdrawn_guesses) == (2, 0)  # and truly nothing of W in it


def test_a_run_that_would_reuse_a_withdrawn_guess_asks_people_again(app_client):
    # Every run starts from the same cell: with reuse on, a run's first readable prefix is
    # often another's (runs 0 and 2 of seed 1 both step up first), in later episodes too.
    create(app_client, learning_config(conditions=[{"observer": "human", "runs": 12}], episodes=4,
                                       tasks_per_participant=100,
                                       human_feedback={"judged_episodes": "all", "every_steps": 50}))  # fmt: skip
    w = Person(app_client, "study")
    for _ in range(6):
        task = w.task()
        if task["status"] != "task":
            break
        assert w.answer_target(task).status_code == 200
    with db_of(app_client).transaction() as session:
        answered = session.scalars(select(Response.snippet_id)).all()
        used = session.scalars(
            select(Feedback).where(Feedback.snippet_id.in_(answered), Feedback.source == "participant")
        ).all()
        runs_of = dict(session.execute(select(Snippet.id, Snippet.run_id).where(Snippet.id.in_(answered))).all())
        reused = [f for f in used if f.run_id != runs_of[f.snippet_id]]
        assert reused, "another run reused one of W's prefixes"
        keys = set(session.scalars(select(Snippet.prefix_key).where(Snippet.id.in_(answered))))
    progress_before = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert sum(r["withdrawn_updates"] for r in progress_before["runs"]) == 0
    app_client.post("/api/v1/participant/withdraw", headers=w.headers)
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert sum(r["withdrawn_updates"] for r in progress["runs"]) == len(used)  # direct and reused alike
    # Everything later: nobody reuses W's prefixes any more; people are asked again.
    o = Person(app_client, "study")
    for _ in range(200):
        task = o.task()
        if task["status"] != "task":
            break
        assert o.answer_target(task).status_code == 200
    with db_of(app_client).transaction() as session:
        later = session.scalars(
            select(Feedback).where(Feedback.snippet_id.in_(answered), Feedback.source == "participant")
        ).all()
        assert len(later) == len(used)  # no new update used a withdrawn guess
        assert all(f.withdrawn_guesses == 1 for f in later)
        # W's prefixes came up again and were put to people afresh
        again = session.scalars(
            select(Snippet).where(Snippet.prefix_key.in_(keys), Snippet.id.not_in(answered))
        ).all()
        assert again and all(s.withdrawn_guesses == 0 for s in again)
        assert all(s.withdrawn_guesses == 1 for s in session.scalars(select(Snippet).where(Snippet.id.in_(answered))))


# ---------------------------------------------------------------- 9 bad input
BAD_ANSWERS = [
    ({"goal": "0"}, "goal"),
    ({"goal": True}, "goal"),
    ({"goal": 2**63}, "goal"),
    ({"stop_step": 10**20}, "stop_step"),
    ({"stop_step": 2**63}, "stop_step"),
    ({"stop_step": 2**31}, "stop_step"),
    ({"confidence": "5"}, "confidence"),
    ({"client_shown_at": "2026\x00"}, "client_shown_at"),
    ({"task_id": "a\x00b"}, "task_id"),
    ({"client_answered_at": "\udfff"}, "client_answered_at"),
    ({"focus_lost": "yes"}, "focus_lost"),
]


@pytest.mark.parametrize(("change", "field"), BAD_ANSWERS)
def test_bad_answers_are_refused_naming_the_field_and_write_nothing(app_client, change, field):
    create(app_client, learning_config())
    p = Person(app_client, "study")
    task = p.task()
    before = row_counts(app_client)
    body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": 0, **change}
    response = send(app_client, "/api/v1/participant/responses", body, p.headers)
    assert response.status_code == 422, response.text
    assert response.json()["error"] == "invalid_request" and field in response.json()["message"]
    assert row_counts(app_client) == before


def test_infinite_response_time_is_refused(app_client):
    create(app_client, learning_config())
    p = Person(app_client, "study")
    task = p.task()
    body = json.dumps({"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": 0})
    raw = body[:-1] + ', "response_time_ms": 1e400}'  # JSON's number syntax allows it; floats overflow
    response = app_client.post(
        "/api/v1/participant/responses", content=raw,
        headers={**p.headers, "Content-Type": "application/json"},
    )  # fmt: skip
    assert response.status_code == 422 and "response_time_ms" in response.json()["message"]
    with db_of(app_client).transaction() as session:
        assert session.scalars(select(Response)).all() == []


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"consent": "yes"}, "consent"),
        ({"consent": 0}, "consent"),
        ({"consent": True, "PROLIFIC_PID": "a\x00b"}, "PROLIFIC_PID"),
        ({"consent": True, "STUDY_ID": "a\x00b"}, "STUDY_ID"),
        ({"consent": True, "SESSION_ID": "\ud800"}, "SESSION_ID"),
        ({"consent": True, "PROLIFIC_PID": ""}, "PROLIFIC_PID"),
        ({"consent": True, "PROLIFIC_PID": 5}, "PROLIFIC_PID"),
    ],
)
def test_bad_joins_are_refused_and_write_nothing(app_client, body, field):
    create(app_client, learning_config())
    before = row_counts(app_client)
    response = send(app_client, JOIN, body)
    assert response.status_code == 422 and field in response.json()["message"], response.text
    assert row_counts(app_client) == before


@pytest.mark.parametrize("answer", ["\udfff", "a\x00b", "x" * 5_001])
def test_bad_questionnaire_answers_are_refused(app_client, answer):
    create(app_client, learning_config(tasks_per_participant=1,
                                       questionnaire=[{"id": "q", "text": "Why?", "required": False}]))  # fmt: skip
    p = Person(app_client, "study")
    response = send(app_client, "/api/v1/participant/questionnaire", {"answers": {"q": answer}}, p.headers)
    assert response.status_code == 422 and "answers" in response.json()["message"]
    assert row_counts(app_client)["questionnaire_answers"] == 0


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"seed": 2**64}, "seed"),
        ({"seed": 2**31}, "seed"),
        ({"seed": "1"}, "seed"),
        ({"human_feedback": {"deadline_seconds": 1e12}}, "human_feedback.deadline_seconds"),
        ({"human_feedback": {"judged_episodes": [99]}}, "human_feedback.judged_episodes[0]"),
        ({"completion_url": "not a url"}, "completion_url"),
        ({"completion_url": "javascript:alert(1)"}, "completion_url"),
        ({"completion_url": "https://app.prolific.com/submissions/complete"}, "completion_url"),
        ({"completion_url": "https://app.prolific.co/submissions/complete?cc=XYZ"}, "completion_url"),
        ({"title": "a\x00b"}, "title"),
        ({"consent_text": "\udfff"}, "consent_text"),
        ({"environment": {"name": "a\x00", "rows": 3, "cols": 3, "start": [2, 0], "goals": [[0, 0], [0, 2]]}},
         "environment"),
        ({"parameters": {"alpha": 1e400}}, "parameters"),
        ({"parameters": {"max_steps": 10**9}}, "parameters"),
        ({"tasks_per_participant": True}, "tasks_per_participant"),
        ({"pilot": "false"}, "pilot"),
        # 11: study size
        ({"conditions": [{"observer": "Q-L", "runs": 68}], "episodes": 9212}, "episodes"),
        ({"conditions": [{"observer": "Q-L", "runs": 300}, {"observer": "Q-OBS-P", "runs": 300}]}, "conditions"),
        ({"episodes": 10**6}, "episodes"),
    ],
)
def test_bad_study_configs_are_refused_and_create_nothing(app_client, change, field):
    response = send(app_client, "/api/v1/admin/studies", learning_config(**change), ADMIN)
    assert response.status_code == 422, response.text
    assert field in response.json()["message"], response.json()
    assert row_counts(app_client)["studies"] == 0


def test_practice_path_errors_come_with_the_other_field_errors(app_client):
    config = learning_config(practice=[{"path": [[8, 4], [6, 4]], "goal": 1}], episodes=0, seed=-1)
    response = app_client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert response.status_code == 422
    fields = {e["field"] for e in response.json()["errors"]}
    assert {"practice[0].path[1]", "episodes", "seed"} <= fields, fields


@pytest.mark.parametrize("path", ["/api/v1/studies/a%00b", "/api/v1/studies/%ED%A0%80"])
def test_unstorable_slugs_are_404_not_500(app_client, path):
    assert app_client.get(path).status_code == 404
    assert app_client.post(path + "/participants", json={"consent": True}).status_code == 404


def test_huge_run_ids_are_refused(app_client):
    create(app_client, learning_config())
    for run in (2**31, 2**63, 10**20):
        assert app_client.get(f"/api/v1/admin/studies/study/runs/{run}", headers=ADMIN).status_code == 422


# ---------------------------------------------------------------- 10 sizes
def test_oversized_bodies_are_refused_with_413_before_parsing(app_client):
    create(app_client, learning_config())
    big = b'{"consent": true, "PROLIFIC_PID": "' + b"x" * 200_000 + b'"}'
    for url in (JOIN, "/api/v1/studies/nope/participants", "/api/v1/participant/responses"):
        response = app_client.post(url, content=big, headers={"Content-Type": "application/json"})
        assert response.status_code == 413, (url, response.text)
        assert response.json()["error"] == "body_too_large"
    config = learning_config(slug="big", consent_text="x" * 5_000_000)
    assert app_client.post("/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 413
    assert row_counts(app_client)["participants"] == 0


def test_a_streamed_body_is_cut_off_at_the_limit(app_client):
    create(app_client, learning_config())

    def chunks():
        yield b'{"consent": true, "PROLIFIC_PID": "'
        for _ in range(100):
            yield b"x" * 1000
        yield b'"}'

    response = app_client.post(JOIN, content=chunks(), headers={"Content-Type": "application/json"})
    assert response.status_code == 413 and response.json()["error"] == "body_too_large"
    assert row_counts(app_client)["participants"] == 0


def test_strings_are_bounded(app_client):
    create(app_client, learning_config())
    response = app_client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "x" * 129})
    assert response.status_code == 422 and "PROLIFIC_PID" in response.json()["message"]


# ---------------------------------------------------------------- 12 what participants learn
def test_attention_checks_look_like_tasks(app_client):
    item = {"path": [[8, 4], [7, 4], [6, 4]], "goal": 1}
    create(app_client, learning_config(attention_checks={"items": [item], "every": 1}, tasks_per_participant=3,
                                       conditions=[{"observer": "human", "runs": 3}],
                                       human_feedback={"judged_episodes": [0], "lease_seconds": 77}))  # fmt: skip
    p = Person(app_client, "study")
    seen = []
    while (task := p.task())["status"] == "task":
        with db_of(app_client).transaction() as session:
            kind = session.scalar(
                text("SELECT s.kind FROM snippets s JOIN assignments a ON a.snippet_id = s.id WHERE a.public_id = :id"),
                {"id": task["task"]["id"]},
            )
        seen.append((kind, task))
        assert p.answer(task).status_code == 200
    kinds = [k for k, _ in seen]
    assert "attention" in kinds and "learning" in kinds
    payloads = [(t["task"], t["progress"]) for _, t in seen]
    assert {t["kind"] for t, _ in payloads} == {"learning"} and {t["mode"] for t, _ in payloads} == {"prefix"}
    assert len({tuple(sorted(t)) for t, _ in payloads}) == 1  # the same fields
    assert {p_["total"] for _, p_ in payloads} == {4}  # 3 tasks and the check, counted alike
    assert [p_["done"] for _, p_ in payloads] == [0, 1, 2, 3]
    # the leases run equally long
    from datetime import datetime

    lengths = set()
    for _, t in seen:
        expires = datetime.fromisoformat(t["task"]["expires_at"])
        lengths.add(round((expires - datetime.now(expires.tzinfo)).total_seconds() / 10))
    assert len(lengths) == 1


def test_practice_that_reveals_the_target_is_refused(app_client):
    config = learning_config(practice=[{"path": [[8, 4], [7, 4]], "goal": 0}])  # env1's target
    response = app_client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert response.status_code == 422 and "practice[0].goal" in response.json()["message"]
    assert "target" in response.json()["message"]


CORRIDOR = {"name": "corridor", "rows": 1, "cols": 3, "start": [0, 1], "goals": [[0, 2], [0, 0]]}


def test_snippets_that_end_on_a_goal_are_resolved_by_the_fallback_observer(app_client):
    # On a 1x3 corridor from the middle every first move that is not a bump enters a goal.
    create(app_client, learning_config(environment=CORRIDOR, episodes=3, tasks_per_participant=500,
                                       conditions=[{"observer": "human", "runs": 3}],
                                       human_feedback={"judged_episodes": "all", "reuse_identical_prefixes": False}))  # fmt: skip
    p = Person(app_client, "study")
    for _ in range(500):
        task = p.task()
        if task["status"] != "task":
            break
        assert task["task"]["cells"][-1] not in CORRIDOR["goals"]
        assert p.answer(task).status_code == 200
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert all(r["status"] == "done" for r in progress["runs"])
    with db_of(app_client).transaction() as session:
        for snippet in session.scalars(select(Snippet).where(Snippet.kind == "learning")):
            assert snippet.cells[-1] not in CORRIDOR["goals"]
        model = session.scalars(select(Feedback).where(Feedback.source == "model:Q-OBS-P")).all()
    # every episode ends by entering the target: at least one model update per episode
    assert len(model) >= 3 * 3


# ---------------------------------------------------------------- 13 CSV
def test_spreadsheet_formulas_are_neutralised_in_every_csv(app_client):
    formula = '=HYPERLINK("http://evil.example/?x="&A1,"click")'
    create(app_client, learning_config(tasks_per_participant=1,
                                       questionnaire=[{"id": "q", "text": "Why?", "required": False}]))  # fmt: skip
    p = Person(app_client, "study", pid=formula)
    p.answer_target(p.task())
    app_client.post("/api/v1/participant/questionnaire", json={"answers": {"q": "+1+2"}}, headers=p.headers)
    payments = app_client.get("/api/v1/admin/studies/study/payments", headers=ADMIN).text
    rows = list(csv.DictReader(io.StringIO(payments)))
    assert rows[0]["external_id"] == "'" + formula
    archive = zipfile.ZipFile(io.BytesIO(app_client.get("/api/v1/admin/studies/study/export", headers=ADMIN).content))
    answers = list(csv.DictReader(io.StringIO(archive.read("questionnaire.csv").decode())))
    assert answers[0]["answer"] == "'+1+2"
    feedback = list(csv.DictReader(io.StringIO(archive.read("feedback.csv").decode())))
    assert any(float(f["o_hat"]) >= 0 for f in feedback)  # numbers are left as numbers
    for name in archive.namelist():
        if name.endswith(".csv"):
            for row in csv.reader(io.StringIO(archive.read(name).decode())):
                for cell in row:
                    assert not cell.startswith(("=", "+", "@", "\t", "\r")), (name, cell)


# ---------------------------------------------------------------- 14 headers
@pytest.mark.parametrize("path", ["/api/v1/health", "/openapi.json", "/docs", "/api/v1/studies/nope"])
def test_api_and_docs_carry_security_headers(app_client, path):
    response = app_client.get(path)
    assert "default-src" in response.headers["content-security-policy"]
    assert response.headers["x-content-type-options"] == "nosniff"


def test_docs_load_only_local_assets(app_client):
    import re

    page = app_client.get("/docs").text
    assets = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert assets and all(a.startswith("/") and not a.startswith("//") for a in assets)
    for asset in assets:
        assert app_client.get(asset).status_code == 200, asset
    assert "cdn" not in page.lower()
    assert "'unsafe-eval'" not in app_client.get("/docs").headers["content-security-policy"]


def test_identities_and_tokens_are_stored_one_per_join(app_client):
    create(app_client, learning_config())
    Person(app_client, "study", pid="T", session_id="ST")
    Person(app_client, "study", pid="T", session_id="ST")
    with db_of(app_client).transaction() as session:
        assert session.scalar(select(func.count()).select_from(Identity)) == 1
        assert session.scalar(select(func.count()).select_from(ParticipantToken)) == 2


def test_docs_render_offline_in_chromium(tmp_path):
    """/docs in a real browser that may reach nothing but the server: Swagger UI renders."""
    from pathlib import Path

    playwright = pytest.importorskip("playwright.sync_api")
    if not Path("/usr/bin/chromium").exists():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from tests.servers import Server, free_port

    server = Server(f"sqlite:///{tmp_path / 'docs.sqlite'}", free_port())
    server.start()
    try:
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                        args=["--no-sandbox", "--disable-background-networking", "--disable-gpu"])  # fmt: skip
            page = browser.new_page()
            outside: list[str] = []
            problems: list[str] = []

            def route(r):
                if r.request.url.startswith(server.base):
                    r.continue_()
                else:  # offline: nothing beyond the server
                    outside.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.goto(f"{server.base}/docs")
            page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
            assert "Legibility study server" in page.locator(".swagger-ui .info .title").inner_text()
            page.wait_for_selector(".opblock-tag", timeout=30_000)
            assert page.locator(".opblock").count() >= 14
            browser.close()
    finally:
        server.stop()
    assert outside == [] and problems == [], (outside, problems)


def test_an_unstorable_participant_id_is_refused(app_client):
    create(app_client, learning_config())
    response = app_client.post("/api/v1/admin/studies/study/participants/a%00b/withdraw", headers=ADMIN)
    assert response.status_code == 422


def test_a_join_waiting_too_long_for_a_lock_is_answered_busy_not_hung(database_url):
    """PostgreSQL: joins of a study queue on an advisory lock; one that waits past the lock
    timeout gets 503 with Retry-After and changes nothing."""
    if not database_url.startswith("postgresql"):
        return  # SQLite serialises writers with its own lock (busy_timeout)
    from fastapi.testclient import TestClient
    from sqlalchemy import create_engine

    from server.app import create_app
    from server.settings import Settings
    from tests.factories import ADMIN_TOKEN

    settings = Settings(database_url=database_url, admin_token=ADMIN_TOKEN, background_worker=False,
                        lock_timeout_ms=300)  # fmt: skip
    with TestClient(create_app(settings)) as client:
        create(client, learning_config())
        holder = create_engine(database_url)
        with holder.connect() as conn:
            study_id = conn.execute(text("SELECT id FROM studies WHERE slug = 'study'")).scalar_one()
            conn.execute(text("SELECT pg_advisory_lock(hashtextextended(:k, 0))"), {"k": f"join-study:{study_id}"})
            started = time.monotonic()
            busy = client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "waiting"})
            assert busy.status_code == 503 and busy.json()["error"] == "busy", busy.text
            assert busy.headers["retry-after"] == "1" and time.monotonic() - started < 5
            conn.execute(text("SELECT pg_advisory_unlock(hashtextextended(:k, 0))"), {"k": f"join-study:{study_id}"})
            conn.commit()
        holder.dispose()
        assert row_counts(client)["participants"] == 0
        assert client.post(JOIN, json={"consent": True, "PROLIFIC_PID": "waiting"}).status_code == 200


def test_the_export_command_neutralises_formulas_too(tmp_path, cli):
    """`legibility export --format csv --payments`, the CLI's CSVs, as a user runs it."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.migrate import upgrade
    from server.settings import Settings
    from tests.factories import ADMIN_TOKEN

    url = f"sqlite:///{tmp_path / 'cli.sqlite'}"
    upgrade(url)
    settings = Settings(database_url=url, admin_token=ADMIN_TOKEN, background_worker=False)
    with TestClient(create_app(settings)) as client:
        create(client, learning_config())
        Person(client, "study", pid="@SUM(A1:A9)")
    cli("export", "--study", "study", "--out", str(tmp_path / "out"), "--db", url, "--payments")
    rows = list(csv.DictReader((tmp_path / "out" / "payments.csv").open()))
    assert rows[0]["external_id"] == "'@SUM(A1:A9)"
