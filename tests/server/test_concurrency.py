"""The join and answer rules under real concurrency: `legibility serve` with several
uvicorn workers on PostgreSQL (the path for studies that outgrow SQLite), raced by
many simultaneous clients. In CI a missing PostgreSQL is a failure, not a skip."""

from __future__ import annotations

import asyncio
import random
import uuid

import httpx
import pytest
from sqlalchemy import text

from tests.factories import ADMIN
from tests.servers import postgres_server, sql

WORKERS = 4


@pytest.fixture(scope="module")
def server():
    with postgres_server(workers=WORKERS, suite="the concurrency suite") as srv:
        yield srv


def create(server, config: dict) -> None:
    response = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=60)
    assert response.status_code == 201, response.text


def study(slug: str, **extra) -> dict:
    return {"kind": "learning", "slug": slug, "environment": "env1", "episodes": 2, "seed": 5,
            "conditions": [{"observer": "human", "runs": 1}], "human_feedback": {"judged_episodes": [0]},
            **extra}  # fmt: skip


async def burst(server, requests: list[tuple[str, dict]]) -> list[httpx.Response]:
    """Send every join at once (one connection each) and wait for all of them."""
    async with httpx.AsyncClient(base_url=server.base, timeout=30,
                                 limits=httpx.Limits(max_connections=len(requests))) as client:  # fmt: skip
        return await asyncio.gather(*(client.post(path, json=body) for path, body in requests))


def statuses(responses: list[httpx.Response]) -> dict[tuple[int, str | None], int]:
    out: dict[tuple[int, str | None], int] = {}
    for r in responses:
        key = (r.status_code, r.json().get("error"))
        out[key] = out.get(key, 0) + 1
    return out


def test_the_quota_holds_under_simultaneous_joins(server):
    create(server, study("quota", participant_quota=10))
    joins = [("/api/v1/studies/quota/participants", {"consent": True, "PROLIFIC_PID": f"q{i}"}) for i in range(40)]
    result = statuses(asyncio.run(burst(server, joins)))
    assert result == {(200, None): 10, (409, "study_full"): 30}, result
    assert sql(server, "SELECT count(*) FROM participants p JOIN studies s ON s.id = p.study_id "
                       "WHERE s.slug = 'quota'")[0][0] == 10  # fmt: skip


def test_one_id_gets_one_participation_in_an_exclusive_group(server):
    create(server, study("group-a", exclusive_group="g"))
    create(server, study("group-b", exclusive_group="g"))
    joins = [
        (f"/api/v1/studies/group-{'ab'[i % 2]}/participants",
         {"consent": True, "PROLIFIC_PID": "racer", "SESSION_ID": "attempt-1"})
        for i in range(20)
    ]  # fmt: skip
    responses = asyncio.run(burst(server, joins))
    result = statuses(responses)
    assert all(code < 500 for code, _ in result), result
    identities = sql(server, "SELECT study_id FROM identities WHERE exclusive_group = 'g' AND external_id = 'racer'")
    assert len(identities) == 1
    # every join to the study it got resumed it; every join to the other was refused
    ok = [r for r in responses if r.status_code == 200]
    assert len({r.json()["participant_id"] for r in ok}) == 1
    assert sum(not r.json()["resumed"] for r in ok) == 1
    assert set(result) <= {(200, None), (409, "already_participated")}, result
    # and the server is still answering promptly
    assert httpx.get(f"{server.base}/api/v1/admin/studies", headers=ADMIN, timeout=5).status_code == 200


def test_the_same_id_joining_at_once_makes_one_participation(server):
    create(server, study("same"))
    body = {"consent": True, "PROLIFIC_PID": "twin", "SESSION_ID": "s-twin"}
    responses = asyncio.run(burst(server, [("/api/v1/studies/same/participants", body)] * 20))
    result = statuses(responses)
    assert result == {(200, None): 20}, result
    assert len({r.json()["participant_id"] for r in responses}) == 1
    assert len({r.json()["token"] for r in responses}) == 20  # one token per device, all valid
    assert sql(server, "SELECT count(*) FROM identities WHERE external_id = 'twin'")[0][0] == 1


async def participant(
    client: httpx.AsyncClient, slug: str, index: int, rng: random.Random, stop: float, tally: list[int]
) -> int:
    joined = await client.post(f"/api/v1/studies/{slug}/participants",
                               json={"consent": True, "PROLIFIC_PID": f"{slug}-{index}"})  # fmt: skip
    assert joined.status_code == 200, joined.text
    headers = {"Authorization": f"Bearer {joined.json()['token']}"}
    answered = 0
    loop = asyncio.get_running_loop()
    while loop.time() < stop and tally[0] < 120:
        state = (await client.get("/api/v1/participant/task", headers=headers)).json()
        if state["status"] == "done":
            break
        if state["status"] != "task":
            await asyncio.sleep(0.05)
            continue
        # Answer around the lease's end now and then: late answers race new leases.
        await asyncio.sleep(rng.choice([0, 0, 0, 0, 0, 0, 1.9, 2.0, 2.1]))
        body = {"response_id": uuid.uuid4().hex, "task_id": state["task"]["id"], "goal": rng.randrange(2)}
        sent = await client.post("/api/v1/participant/responses", json=body, headers=headers)
        assert sent.status_code in (200, 409, 410), sent.text
        answered += sent.status_code == 200
        tally[0] += sent.status_code == 200
    return answered


@pytest.mark.parametrize("guesses", [2, 3])
def test_no_snippet_collects_more_guesses_than_it_needs(server, guesses):
    slug = f"race-{guesses}"
    create(server, {**study(slug), "episodes": 3, "tasks_per_participant": 10_000,
                    "conditions": [{"observer": "human", "runs": 3}],
                    "human_feedback": {"judged_episodes": "all", "guesses_per_snippet": guesses,
                                       "lease_seconds": 2, "reuse_identical_prefixes": False}})  # fmt: skip

    async def crowd() -> list[int]:
        async with httpx.AsyncClient(base_url=server.base, timeout=30,
                                     limits=httpx.Limits(max_connections=64)) as client:  # fmt: skip
            # until 120 answers are stored (or 30 s on a very busy machine)
            stop, tally = asyncio.get_running_loop().time() + 30, [0]
            return await asyncio.gather(
                *(participant(client, slug, i, random.Random(i), stop, tally) for i in range(16))
            )

    answered = sum(asyncio.run(crowd()))
    assert answered >= 30  # enough traffic to race
    over = sql(server, "SELECT count(*) FROM snippets s JOIN studies st ON st.id = s.study_id "
                       "WHERE st.slug = :slug AND s.kind = 'learning' AND s.guesses > s.guesses_needed",
               slug=slug)[0][0]  # fmt: skip
    assert over == 0
    resolved = sql(server, "SELECT s.id, s.o_hat, s.guesses, s.target_guesses FROM snippets s "
                           "JOIN studies st ON st.id = s.study_id "
                           "WHERE st.slug = :slug AND s.kind = 'learning' AND s.status = 'resolved'",
                   slug=slug)  # fmt: skip
    assert len(resolved) >= 5
    for snippet_id, o_hat, n, target in resolved:
        assert n == guesses and o_hat == target / n
        # the O-hat the learner applied is the one stored, never overwritten after
        applied = sql(server, "SELECT o_hat, guesses FROM feedback WHERE snippet_id = :id", id=snippet_id)
        assert applied == [(o_hat, n)]
        counted = sql(server, "SELECT count(*) FROM responses WHERE snippet_id = :id AND counted", id=snippet_id)
        assert counted[0][0] == n


def test_answers_beyond_the_needed_guesses_never_count_nor_overwrite(server):
    """Three leases on a snippet that needs two (what a lease race or an expiry race
    leaves behind: forged here, so the race is certain), answered at the same instant."""
    slug = "forged"
    create(server, {**study(slug), "tasks_per_participant": 100,
                    "conditions": [{"observer": "human", "runs": 6}],
                    "human_feedback": {"judged_episodes": "all", "guesses_per_snippet": 2, "lease_seconds": 60}})  # fmt: skip

    async def round_(number: int) -> None:
        async with httpx.AsyncClient(base_url=server.base, timeout=30) as client:
            people = []
            for who in "abc":
                joined = await client.post(f"/api/v1/studies/{slug}/participants",
                                           json={"consent": True, "PROLIFIC_PID": f"{who}{number}"})  # fmt: skip
                people.append({"Authorization": f"Bearer {joined.json()['token']}"})
            first = (await client.get("/api/v1/participant/task", headers=people[0])).json()["task"]
            second = (await client.get("/api/v1/participant/task", headers=people[1])).json()["task"]
            assert first["cells"] == second["cells"]  # both leased the oldest snippet
            forged = uuid.uuid4().hex[:16]
            with server.engine.begin() as conn:
                conn.execute(text(
                    "INSERT INTO assignments (public_id, snippet_id, participant_id, status, issued_at, expires_at) "
                    "SELECT :forged, a.snippet_id, p.id, 'leased', now(), now() + interval '60 seconds' "
                    "FROM assignments a, participants p WHERE a.public_id = :task AND p.id = ("
                    "SELECT participant_id FROM identities WHERE external_id = :pid)"),
                    {"forged": forged, "task": first["id"], "pid": f"c{number}"})  # fmt: skip
            tasks = [first["id"], second["id"], forged]
            answers = await asyncio.gather(*(
                client.post("/api/v1/participant/responses", headers=headers,
                            json={"response_id": uuid.uuid4().hex, "task_id": task, "goal": 0})
                for headers, task in zip(people, tasks, strict=True)
            ))  # fmt: skip
            assert [a.status_code for a in answers] == [200, 200, 200]  # every answer is kept

    for number in range(6):
        asyncio.run(round_(number))
    rows = sql(server, "SELECT s.id, s.guesses, s.guesses_needed, s.o_hat, s.target_guesses, "
                       "(SELECT count(*) FROM responses r WHERE r.snippet_id = s.id), "
                       "(SELECT count(*) FROM responses r WHERE r.snippet_id = s.id AND r.counted) "
                       "FROM snippets s JOIN studies st ON st.id = s.study_id "
                       "WHERE st.slug = 'forged' AND s.kind = 'learning' AND s.status = 'resolved'")  # fmt: skip
    assert len(rows) >= 6
    three = [r for r in rows if r[5] == 3]
    assert len(three) == 6
    for snippet_id, guesses, needed, o_hat, target, _stored, counted in three:
        assert (guesses, counted) == (needed, needed)
        assert o_hat == target / guesses
        assert sql(server, "SELECT o_hat FROM feedback WHERE snippet_id = :id", id=snippet_id) == [(o_hat,)]


def test_devices_of_one_participant_asking_at_once_share_one_lease(server):
    create(server, {**study("devices"), "practice": [{"path": [[8, 4], [8, 3]], "goal": 1}]})
    body = {"consent": True, "PROLIFIC_PID": "two-phones", "SESSION_ID": "s-phones"}
    joined = asyncio.run(burst(server, [("/api/v1/studies/devices/participants", body)] * 8))
    tokens = [r.json()["token"] for r in joined]

    async def ask() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=server.base, timeout=30,
                                     limits=httpx.Limits(max_connections=len(tokens))) as client:  # fmt: skip
            return await asyncio.gather(*(
                client.get("/api/v1/participant/task", headers={"Authorization": f"Bearer {t}"}) for t in tokens
            ))  # fmt: skip

    answers = asyncio.run(ask())
    assert [a.status_code for a in answers] == [200] * len(tokens), [a.text for a in answers]
    assert len({a.json()["task"]["id"] for a in answers}) == 1  # the practice item, leased once
