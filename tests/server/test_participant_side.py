"""Issue "The participant side in the open": a hostile probe's findings, each over HTTP against a
real `legibility serve`. A withdrawal is final; invented ids cannot fill a study (rate limits,
a short quota hold for joins that never answer, refusals stored as counts); one admin config
cannot stall the participants; a response id is one participant's own."""

from __future__ import annotations

import csv
import io
import os
import sqlite3
import threading
import time
import uuid
import zipfile
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import make_url

from server.db import WAL_AUTOCHECKPOINT_PAGES
from tests.factories import ADMIN, learning_config, preview_ids
from tests.servers import Server, free_port

TASK = "/api/v1/participant/task"
RESPONSES = "/api/v1/participant/responses"
WITHDRAW = "/api/v1/participant/withdraw"
QUESTIONNAIRE = "/api/v1/participant/questionnaire"


def join_path(slug: str) -> str:
    return f"/api/v1/studies/{slug}/participants"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for the module (SQLite), joins holding a quota slot for 1 s."""
    path = tmp_path_factory.mktemp("side") / "study.sqlite"
    srv = Server(f"sqlite:///{path}", free_port(), env={"LEGIBILITY_JOIN_HOLD_SECONDS": "1"})
    srv.start()
    yield srv
    srv.stop()


def client(server: Server, address: str = "127.0.0.1") -> httpx.Client:
    """A client whose connections come from ``address`` (any 127.x.y.z reaches the server)."""
    return httpx.Client(base_url=server.base, transport=httpx.HTTPTransport(local_address=address), timeout=60)


def new_study(http: httpx.Client, **overrides: Any) -> str:
    slug = f"s-{uuid.uuid4().hex[:10]}"
    created = http.post("/api/v1/admin/studies", json=learning_config(slug, **overrides), headers=ADMIN)
    assert created.status_code == 201, created.text
    return slug


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def export_tables(http: httpx.Client, slug: str) -> dict[str, list[dict[str, str]]]:
    exported = http.get(f"/api/v1/admin/studies/{slug}/export", headers=ADMIN)
    assert exported.status_code == 200
    with zipfile.ZipFile(io.BytesIO(exported.content)) as archive:
        return {
            name.removesuffix(".csv"): list(csv.DictReader(io.StringIO(archive.read(name).decode())))
            for name in archive.namelist()
            if name.endswith(".csv")
        }


# ------------------------------------------------------------------ 1 withdrawal is final
def test_a_withdrawal_revokes_every_token_and_leaves_nothing_behind(server):
    with client(server) as http:
        slug = new_study(http, tasks_per_participant=2, questionnaire=[{"id": "age", "text": "Your age?"}])
        join = {"consent": True, "PROLIFIC_PID": "WITHDRAWER", "SESSION_ID": "S1"}
        first = http.post(join_path(slug), json=join).json()
        second = http.post(join_path(slug), json=join).json()  # a second device of the same attempt
        assert second["resumed"] is True
        task = http.get(TASK, headers=bearer(first["token"])).json()
        answered = http.post(RESPONSES, headers=bearer(first["token"]),
                             json={"response_id": "answer-0001", "task_id": task["task"]["id"], "goal": 0})  # fmt: skip
        assert answered.status_code == 200
        withdrawn = http.post(WITHDRAW, headers=bearer(first["token"]))
        assert withdrawn.json() == {"status": "withdrawn", "deleted_responses": 1}
        public_id = first["participant_id"]
        for token in (first["token"], second["token"]):
            for method, path, body in (
                ("GET", TASK, None),
                ("POST", RESPONSES, {"response_id": "answer-0002", "task_id": task["task"]["id"], "goal": 0}),
                ("POST", QUESTIONNAIRE, {"answers": {"age": "41"}}),
                ("POST", WITHDRAW, None),
            ):
                refused = http.request(method, path, headers=bearer(token), json=body)
                assert refused.status_code == 410, (method, path, refused.text)
                assert refused.json()["error"] == "withdrawn", refused.text
                assert "withdrew" in refused.json()["message"]
        # joining again: the same attempt is told it withdrew; another attempt learns nothing
        again = http.post(join_path(slug), json=join)
        assert again.status_code == 410 and again.json()["error"] == "withdrawn"
        with_token = http.post(join_path(slug), json={**join, "SESSION_ID": "S2"}, headers=bearer(first["token"]))
        assert with_token.status_code == 410 and with_token.json()["error"] == "withdrawn"
        stranger = http.post(join_path(slug), json={**join, "SESSION_ID": "S-guess"})
        assert stranger.status_code == 409 and stranger.json()["error"] == "attempt_mismatch"
        # nothing of theirs in the export or on the dashboard
        tables = export_tables(http, slug)
        for table, rows in tables.items():
            if table != "codebook":
                assert all(public_id not in row.values() for row in rows), table
        assert tables["questionnaire"] == [] and tables["responses"] == []
        progress = http.get(f"/api/v1/admin/studies/{slug}", headers=ADMIN).json()
        assert progress["responses"] == 0 and progress["recent_answers"] == []
        assert progress["participants"] == {"withdrawn": 1}


# ------------------------------------------------------------------ 2 invented ids
def test_joins_and_refusals_are_rate_limited_per_address_and_per_study(tmp_path):
    limits = {
        "LEGIBILITY_JOIN_RATE_PER_ADDRESS": "3/minute", "LEGIBILITY_JOIN_RATE_PER_STUDY": "5/minute",
        "LEGIBILITY_REFUSAL_RATE_PER_ADDRESS": "2/minute", "LEGIBILITY_REFUSAL_RATE_PER_STUDY": "4/minute",
    }  # fmt: skip
    srv = Server(f"sqlite:///{tmp_path / 'limits.sqlite'}", free_port(), env=limits)
    srv.start()
    try:
        with client(srv) as http:
            slug = new_study(http)
            statuses = [http.post(join_path(slug), json={"consent": True}).status_code for _ in range(4)]
            assert statuses == [200, 200, 200, 429]
            limited = http.post(join_path(slug), json={"consent": True, "PROLIFIC_PID": "fake-1"})
            assert limited.status_code == 429 and limited.json()["error"] == "rate_limited"
            assert 1 <= int(limited.headers["retry-after"]) <= 60
            assert "per address" in limited.json()["message"]
            # another study from the same address: the same per-address limit
            other = new_study(http)
            assert http.post(join_path(other), json={"consent": True}).status_code == 429
            # the researcher's own pilots (valid preview links, pilot bots) are not limited, a forged one is refused
            for _ in range(4):
                ids = preview_ids(http, slug)
                assert http.post(join_path(slug), json={"consent": True, **ids}).status_code == 200
            forged = {**ids, "preview": ids["preview"][:-4] + "0000"}
            assert http.post(join_path(slug), json={"consent": True, **forged}).json()["error"] == "invalid_preview"
            assert http.post(join_path(slug), json={"consent": True}).status_code == 429
        # the study's limit holds whatever the addresses
        codes = []
        for n in range(2, 6):
            with client(srv, f"127.0.0.{n}") as http:
                codes.append(http.post(join_path(slug), json={"consent": True}).status_code)
        assert codes == [200, 200, 429, 429]  # 3 + 2 = the study's 5 a minute
        # refusals: limited too, and counted (not stored one by one)
        with client(srv, "127.0.0.9") as http:
            declined = [http.post(join_path(other), json={"consent": False}) for _ in range(3)]
            assert [d.status_code for d in declined] == [200, 200, 429]
            assert declined[2].json()["error"] == "rate_limited" and "retry-after" in declined[2].headers
            progress = http.get(f"/api/v1/admin/studies/{other}", headers=ADMIN).json()
            assert progress["refusals"] == 2
    finally:
        srv.stop()


def test_the_default_limits_let_a_platform_launch_through(monkeypatch):
    """Prolific can send hundreds of people in a study's first minutes, each from an address of
    their own: the per-study defaults allow a few hundred joins a minute, the per-address ones
    about ten."""
    from limits import parse

    from server.settings import Settings

    for name in list(os.environ):
        if name.startswith("LEGIBILITY_"):
            monkeypatch.delenv(name)
    settings = Settings()
    per_minute = {
        name: (item := parse(getattr(settings, name))).amount * 60 / item.get_expiry()
        for name in ("join_rate_per_address", "join_rate_per_study", "refusal_rate_per_address",
                     "refusal_rate_per_study")
    }  # fmt: skip
    assert per_minute["join_rate_per_study"] >= 300 and per_minute["refusal_rate_per_study"] >= 100
    assert 5 <= per_minute["join_rate_per_address"] <= 20 and per_minute["refusal_rate_per_address"] <= 20
    assert 60 <= settings.join_hold_seconds <= 120


def test_a_join_that_never_answers_holds_its_quota_slot_only_briefly(server):
    with client(server) as http:
        slug = new_study(http, participant_quota=2)  # a task lease of 300 s; joins hold 1 s here
        worker = http.post(join_path(slug), json={"consent": True}).json()
        task = http.get(TASK, headers=bearer(worker["token"])).json()
        stored = http.post(RESPONSES, headers=bearer(worker["token"]),
                           json={"response_id": "worker-0001", "task_id": task["task"]["id"], "goal": 0})  # fmt: skip
        assert stored.status_code == 200
        idle = http.post(join_path(slug), json={"consent": True})
        assert idle.status_code == 200
        full = http.post(join_path(slug), json={"consent": True})
        assert full.status_code == 409 and full.json()["error"] == "study_full"
        time.sleep(1.2)  # the idle join answered nothing: its slot is free, the worker keeps theirs
        assert http.post(join_path(slug), json={"consent": True}).status_code == 200
        assert http.post(join_path(slug), json={"consent": True}).json()["error"] == "study_full"


def test_refusals_are_stored_as_counts_and_reported_as_declined(server):
    with client(server) as http:
        slug = new_study(http)
        for _ in range(5):
            assert http.post(join_path(slug), json={"consent": False}).json() == {"status": "declined"}
        tables = export_tables(http, slug)
        assert [(r["day"], r["refusals"]) for r in tables["refusals"]] == [(time.strftime("%Y-%m-%d", time.gmtime()), "5")]
        progress = http.get(f"/api/v1/admin/studies/{slug}", headers=ADMIN).json()
        assert progress["refusals"] == 5
        listed = {s["slug"]: s for s in http.get("/api/v1/admin/studies", headers=ADMIN).json()}
        assert listed[slug]["declined"] == 5
    from sqlalchemy import create_engine, text

    engine = create_engine(server.url)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM refusal_counts")).scalar_one() >= 1
        assert "refusals" not in {r[0] for r in conn.execute(text("SELECT name FROM sqlite_master"))}
    engine.dispose()


# ------------------------------------------------------------------ 3 one config stalls everyone
def big_environment(goals: int) -> dict[str, Any]:
    cells = [[r, c] for r in range(0, 100, 9) for c in range(0, 100, 9)][1 : goals + 1]
    return {"name": "big", "rows": 100, "cols": 100, "start": [99, 99], "goals": cells}


def test_more_goals_than_the_palette_has_colours_are_refused(server):
    with client(server) as http:
        config = learning_config("many-goals", environment=big_environment(9))
        refused = http.post("/api/v1/admin/studies", json=config, headers=ADMIN)
        assert refused.status_code == 422, refused.text
        assert "at most 8 goals" in refused.text
        many = learning_config("many-goals", environment={**big_environment(8), "goals": big_environment(600)["goals"]})
        started = time.monotonic()
        refused = http.post("/api/v1/admin/studies", json=many, headers=ADMIN)
        assert refused.status_code == 422 and time.monotonic() - started < 2


def test_joins_are_not_blocked_while_a_big_study_is_created(server):
    with client(server) as http:
        slug = new_study(http, participant_quota=100_000)
    big = learning_config(f"big-{uuid.uuid4().hex[:6]}", environment=big_environment(8), episodes=2,
                          conditions=[{"observer": "human", "runs": 100}, {"observer": "Q-OBS-P", "runs": 100}])  # fmt: skip
    outcome: dict[str, Any] = {}

    def create() -> None:
        with client(server) as admin:
            started = time.monotonic()
            outcome["created"] = admin.post("/api/v1/admin/studies", json=big, headers=ADMIN).status_code
            outcome["seconds"] = time.monotonic() - started

    latencies = []
    with client(server) as http:
        http.post(join_path(slug), json={"consent": True})  # a warm connection
        creating = threading.Thread(target=create)
        creating.start()
        while creating.is_alive():
            started = time.monotonic()
            joined = http.post(join_path(slug), json={"consent": True})
            latencies.append(time.monotonic() - started)
            assert joined.status_code == 200, joined.text
            time.sleep(0.02)
        creating.join()
    assert outcome["created"] == 201
    database = make_url(server.url).database
    assert database is not None
    with sqlite3.connect(database) as connection:
        page_size = connection.execute("PRAGMA page_size").fetchone()[0]
    wal = os.path.getsize(f"{database}-wal")
    print(f"created in {outcome['seconds']:.2f} s; {len(latencies)} joins meanwhile, the slowest "
          f"{max(latencies):.3f} s; the write-ahead log {wal / 1e6:.1f} MB")  # fmt: skip
    # The study's ~93 MB of learner state went through the write-ahead log a part at a time: it
    # never reached SQLite's automatic threshold, where one commit copies it all while every
    # writer waits (before: the log at 84 MB and a join held up 0.26-0.78 s; the whole creation
    # in one transaction: 2.1-3.5 s). Now 0.09-0.35 s, most of it the creation's CPU.
    assert wal < WAL_AUTOCHECKPOINT_PAGES * page_size
    assert max(latencies) < 0.5


# ------------------------------------------------------------------ 4 response ids per participant
def test_a_response_id_used_once_is_refused_for_another_task_and_changes_nothing(server):
    """The one statement that authenticates an answer also finds the response stored under its id:
    resent for the same task it is a duplicate, for another task (or for none) 409, nothing written."""
    with client(server) as http:
        slug = new_study(http)
        headers = bearer(http.post(join_path(slug), json={"consent": True}).json()["token"])
        first = http.get(TASK, headers=headers).json()["task"]["id"]
        stored = http.post(RESPONSES, headers=headers, json={"response_id": "used-once", "task_id": first, "goal": 0})
        assert stored.status_code == 200 and stored.json()["duplicate"] is False, stored.text
        second = http.get(TASK, headers=headers).json()
        assert second["task"]["id"] != first and second["progress"]["done"] == 1
        for task_id in (second["task"]["id"], "no-such-task"):
            taken = http.post(RESPONSES, headers=headers, json={"response_id": "used-once", "task_id": task_id, "goal": 1})
            assert taken.status_code == 409 and taken.json()["error"] == "response_id_taken", taken.text
        again = http.post(RESPONSES, headers=headers, json={"response_id": "used-once", "task_id": first, "goal": 1})
        assert again.status_code == 200 and again.json()["duplicate"] is True, again.text
        assert http.get(TASK, headers=headers).json() == second  # the same lease, nothing counted
        fresh = http.post(RESPONSES, headers=headers,
                          json={"response_id": "used-twice", "task_id": second["task"]["id"], "goal": 1})  # fmt: skip
        assert fresh.status_code == 200 and fresh.json()["duplicate"] is False, fresh.text
        tables = export_tables(http, slug)
        assert sorted(r["response_id"] for r in tables["responses"]) == ["used-once", "used-twice"]


def test_a_response_id_is_unique_per_participant_only(server):
    with client(server) as http:
        slug = new_study(http)
        one, two = (http.post(join_path(slug), json={"consent": True}).json() for _ in range(2))
        task_one = http.get(TASK, headers=bearer(one["token"])).json()
        task_two = http.get(TASK, headers=bearer(two["token"])).json()
        first = http.post(RESPONSES, headers=bearer(one["token"]),
                          json={"response_id": "the-same-id", "task_id": task_one["task"]["id"], "goal": 0})  # fmt: skip
        assert first.status_code == 200 and first.json()["duplicate"] is False
        other = http.post(RESPONSES, headers=bearer(two["token"]),
                          json={"response_id": "the-same-id", "task_id": task_two["task"]["id"], "goal": 1})  # fmt: skip
        assert other.status_code == 200, other.text
        assert other.json() == {"status": "stored", "response_id": "the-same-id", "duplicate": False}
        again = http.post(RESPONSES, headers=bearer(one["token"]),
                          json={"response_id": "the-same-id", "task_id": task_one["task"]["id"], "goal": 0})  # fmt: skip
        assert again.status_code == 200 and again.json() == {**first.json(), "duplicate": True}
        tables = export_tables(http, slug)
        assert sorted(r["participant"] for r in tables["responses"] if r["response_id"] == "the-same-id") == sorted(
            [one["participant_id"], two["participant_id"]]
        )


def test_task_ids_are_issued_in_time_order_and_answer_only_for_their_participant(server):
    """A task id starts with its lease's time, so that each new one goes at the end of the ids'
    unique index (benchmarks/README.md, session 14); the rest is random, and the id opens nothing
    without its participant's token."""
    with client(server) as http:
        slug = new_study(http, episodes=20, conditions=[{"observer": "human", "runs": 6}],
                         human_feedback={"judged_episodes": "all"}, tasks_per_participant=10)  # fmt: skip
        tokens = [http.post(join_path(slug), json={"consent": True}).json()["token"] for _ in range(3)]
        issued = []
        for round_ in range(4):
            for token in tokens:
                task = http.get(TASK, headers=bearer(token)).json()["task"]
                issued.append(task["id"])
                answer = {"response_id": f"answer-{round_}", "task_id": task["id"], "goal": 0}
                assert http.post(RESPONSES, headers=bearer(token), json=answer).status_code == 200
        assert issued == sorted(issued) and len(set(issued)) == len(issued)
        assert len({task_id[13:] for task_id in issued}) == len(issued)  # the random part differs too
        leased = http.get(TASK, headers=bearer(tokens[0])).json()["task"]["id"]
        other = http.post(RESPONSES, headers=bearer(tokens[1]), json={"response_id": "not-mine-1", "task_id": leased, "goal": 0})
        assert other.status_code == 403 and other.json()["error"] == "not_your_task", other.text
