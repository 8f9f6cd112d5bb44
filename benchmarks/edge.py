"""The participant routes' HTTP edge: what answering them costs around the unit of work.

    python benchmarks/edge.py [--pairs 3000] [--rounds 3]

One GET /api/v1/participant/task and one POST /api/v1/participant/responses (a "pair"),
driven through the ASGI app directly (no sockets, no uvicorn), with ``Database.run``
replaced by the answer it gave once for real: what is measured is everything but the unit
of work. Two apps, interleaved round by round, in microseconds of process CPU per pair:

* ``fastapi``: the app as served (routing, parameter solving, its middlewares, the Edge
  middleware, response objects);
* ``harness``: an ASGI app that sends a fixed answer at once (what driving costs).

(Until session 8 a hand-written ASGI loop answered the two routes in front of FastAPI, at
~8 µs a pair against FastAPI's ~140 µs; benchmarks/README.md, "Session 8", says why it went.)
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.app import create_app
from server.db import Database
from server.migrate import upgrade
from server.settings import Settings

TASK, RESPONSES = "/api/v1/participant/task", "/api/v1/participant/responses"


async def call(app: Any, method: str, path: str, headers: dict[str, str], body: bytes = b"") -> tuple[int, bytes]:
    """One request as uvicorn hands it to the app (headers lowercased, the body in one message)."""
    raw = [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [*raw, (b"content-length", str(len(body)).encode())],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}  # fmt: skip
    out: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        out.append(message)

    await app(scope, receive, send)
    return out[0]["status"], b"".join(m.get("body", b"") for m in out[1:])


async def harness(scope: Any, receive: Any, send: Any) -> None:
    await receive()
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"application/json")]})
    await send({"type": "http.response.body", "body": b"{}"})


def apps(folder: str) -> tuple[dict[str, Any], dict[str, str], bytes]:
    """The apps on one study with one participant; their ``Database.run`` answers canned."""
    url = f"sqlite:///{folder}/edge.sqlite"
    upgrade(url)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import throughput

    built = {"fastapi": create_app(Settings(database_url=url, admin_token="edge-benchmark", background_worker=False,
                                  join_rate_per_address="1000000/minute"))}
    from fastapi.testclient import TestClient

    with TestClient(built["fastapi"]) as client:  # the study and a participant, through the API
        admin = {"Authorization": "Bearer edge-benchmark"}
        client.post("/api/v1/admin/studies", json=throughput.participant_study("s", 1), headers=admin)
        token = client.post("/api/v1/studies/s/participants", json={"consent": True}).json()["token"]
        headers = {"Authorization": f"Bearer {token}", "content-type": "application/json"}
        task = client.get(TASK, headers=headers).json()
        body = json.dumps({"response_id": "edge-benchmark-1", "task_id": task["task"]["id"], "goal": 0}).encode()
        ack = client.post(RESPONSES, content=body, headers=headers).json()
    answers = itertools.cycle([task, ack])  # every pair asks for a task, then answers it

    async def canned(work: Any, *, committed: Any = None) -> Any:
        return next(answers)

    for app in built.values():
        app.state.db = Database(url)
        app.state.db.run = canned
    built["harness"] = harness
    return built, headers, body


async def measure(pairs: int, rounds: int) -> None:
    built, headers, body = apps(tempfile.mkdtemp())
    results: dict[str, list[float]] = {name: [] for name in built}
    for round_ in range(rounds + 1):  # the first round warms up
        for name, app in built.items():
            start = time.process_time()
            for _ in range(pairs):
                got, _ = await call(app, "GET", TASK, headers)
                sent, _ = await call(app, "POST", RESPONSES, headers, body)
                assert got == sent == 200, (name, got, sent)
            if round_:
                results[name].append((time.process_time() - start) / pairs * 1e6)
    for name, times in results.items():
        print(f"{name:8s} {min(times):6.1f} us per pair (best of {rounds}; all: {', '.join(f'{t:.1f}' for t in times)})")
    fastapi, bare = (min(results[n]) for n in ("fastapi", "harness"))
    print(f"edge per pair, the harness taken off: FastAPI {fastapi - bare:.1f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    asyncio.run(measure(args.pairs, args.rounds))


if __name__ == "__main__":
    main()
