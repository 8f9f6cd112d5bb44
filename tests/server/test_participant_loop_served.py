"""A real `legibility serve` answers the participant loop in front of FastAPI: a tracer
(a ``sitecustomize`` on the server's PYTHONPATH) writes down every request FastAPI's
router sees, and the loop's valid requests never reach it, while the requests the loop hands
on (a malformed or oversized body) and every other route do. Over real sockets, so a body
arrives as uvicorn cuts it into messages."""

from __future__ import annotations

import json
import os
from pathlib import Path

import httpx

from tests.factories import ADMIN, learning_config
from tests.servers import Server, free_port

TASK = "/api/v1/participant/task"
RESPONSES = "/api/v1/participant/responses"
TRACER = """
import os
import fastapi.routing

_log = os.environ["LEGIBILITY_TEST_ROUTER_LOG"]
_app = fastapi.routing.APIRouter.app


async def app(self, scope, receive, send):
    if scope["type"] == "http":
        with open(_log, "a") as out:
            out.write(f"{scope['method']} {scope['path']}\\n")
    await _app(self, scope, receive, send)


fastapi.routing.APIRouter.app = app
"""


def test_a_real_server_answers_the_participant_loop_without_fastapi_routing(tmp_path: Path, monkeypatch):
    (tmp_path / "tracer").mkdir()
    (tmp_path / "tracer" / "sitecustomize.py").write_text(TRACER)
    log = tmp_path / "router.log"
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join(filter(None, [str(tmp_path / "tracer"), os.environ.get("PYTHONPATH")]))
    )
    monkeypatch.setenv("LEGIBILITY_TEST_ROUTER_LOG", str(log))
    server = Server(f"sqlite:///{tmp_path / 'study.sqlite'}", free_port())
    server.start()
    try:
        with httpx.Client(base_url=server.base) as http:
            answers = drive(http)
    finally:
        server.stop()
    seen = log.read_text().splitlines()
    assert "GET /api/v1/health" in seen and "POST /api/v1/admin/studies" in seen  # the tracer works
    assert f"GET {TASK}" not in seen  # every task came from the loop
    # the answers the loop stored reached no router; the two bodies it handed on did
    assert seen.count(f"POST {RESPONSES}") == 2
    assert [a.status_code for a in answers] == [200, 200, 200, 200, 422, 413]
    stored = [a.json() for a in answers[1::2][:2]]
    assert [s["duplicate"] for s in stored] == [False, False]
    for answer in answers:
        assert answer.headers["content-type"] == "application/json"
        assert answer.headers["cache-control"] == "no-store"
        assert answer.headers["content-security-policy"] == "default-src 'none'; frame-ancestors 'none'"
    assert answers[4].json()["errors"] == [{"field": "goal", "message": "Field required"}]
    assert answers[5].json()["error"] == "body_too_large"


def drive(http: httpx.Client) -> list[httpx.Response]:
    """Two tasks and their answers (the second streamed in chunks), then a body missing its
    goal and one streamed over the limit."""
    assert http.post("/api/v1/admin/studies", json=learning_config(), headers=ADMIN).status_code == 201
    token = http.post("/api/v1/studies/study/participants", json={"consent": True}).json()["token"]
    headers = {"authorization": f"Bearer {token}", "content-type": "application/json"}
    answers = []
    for n, streamed in enumerate((False, True)):
        task = http.get(TASK, headers=headers)
        body = json.dumps({"response_id": f"answer-{n:04d}", "task_id": task.json()["task"]["id"], "goal": 0})
        content = iter([body[:7].encode(), body[7:].encode()]) if streamed else body.encode()
        answers += [task, http.post(RESPONSES, content=content, headers=headers)]
    answers.append(http.post(RESPONSES, json={"response_id": "answer-9999", "task_id": "x"}, headers=headers))
    oversized = iter([b"{" + b" " * 10_000] * 2)
    answers.append(http.post(RESPONSES, content=oversized, headers=headers))
    return answers
