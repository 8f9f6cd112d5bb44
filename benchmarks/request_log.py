"""What the request log (``server.logs.RequestLog``) adds to a request, in microseconds of CPU.

    python benchmarks/request_log.py [--requests 50000] [--rounds 3]

A request driven straight through an ASGI app that answers at once (no sockets, no uvicorn),
three ways, interleaved round by round: ``bare`` (the app alone), ``off`` (wrapped, the
logger's level filtering INFO out: ``--log-level warning``, the default) and ``on`` (wrapped,
each line formatted as JSON and written to /dev/null: ``--log-level info --log-format json``).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.logs import JsonFormatter, RequestLog

SCOPE = {"type": "http", "method": "GET", "path": "/api/v1/participant/task", "client": ("203.0.113.5", 50000),
         "headers": [(b"authorization", b"Bearer x")], "query_string": b""}  # fmt: skip


async def answer(scope: Any, receive: Any, send: Any) -> None:
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"{}"})


async def drive(app: Any, requests: int) -> float:
    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b""}

    async def send(message: Any) -> None:
        pass

    start = time.process_time()
    for _ in range(requests):
        await app(dict(SCOPE), receive, send)
    return (time.process_time() - start) / requests * 1e6


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--requests", type=int, default=50_000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    off, on = logging.getLogger("bench.off"), logging.getLogger("bench.on")
    off.setLevel(logging.WARNING)
    on.setLevel(logging.INFO)
    handler = logging.FileHandler("/dev/null")
    handler.setFormatter(JsonFormatter())
    on.addHandler(handler)
    on.propagate = off.propagate = False
    apps = {"bare": answer, "off": RequestLog(answer, off), "on": RequestLog(answer, on)}
    best = {name: float("inf") for name in apps}
    for _ in range(args.rounds):
        for name, app in apps.items():
            best[name] = min(best[name], asyncio.run(drive(app, args.requests)))
    for name, us in best.items():
        print(f"{name:>4}: {us:6.2f} us a request ({us - best['bare']:+.2f} over bare)")


if __name__ == "__main__":
    main()
