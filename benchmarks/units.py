"""The participant loop's units of work in-process: CPU and SQL statements per answer pair.

    python benchmarks/units.py [--clients 32] [--pairs 30] [--rounds 4] [--against DIR]

``--clients`` participants of throughput.py's study (every answer resolves a snippet) each do
GET /api/v1/participant/task + POST /api/v1/participant/responses ``--pairs`` times per round,
concurrently, through the ASGI app as served (no sockets, no uvicorn: ``edge.py``'s ``call``),
on a migrated SQLite file with the real ``Database.run`` and its group commit. Printed: process
CPU per answer pair in each round after a warm-up (the best is the figure; the database grows
round by round), and the statements SQLite ran per pair, by kind (counted in a separate round
through the connection's trace callback, whose own cost is left out of the CPU figures: the CPU
rounds run on a connection without it, after one untraced pair apiece).

``--against DIR``: the same, alternated round for round with the checkout at ``DIR`` (another
worktree, e.g. ``git worktree add /tmp/before <commit>``), each in its own process, its code
imported from its own folder; the two best figures and their ratio. The machines here are
noisy (the same code's rounds move by 10-20 %): compare only side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import itertools
import json
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

#: instructions.py's runs: answer pairs a participant before callgrind starts counting.
COUNTING_WARM_UP_PAIRS = 8

#: A statement's kind: its text with numbers and quoted literals left out.
_LITERALS = re.compile(r"\b\d+(\.\d+)?\b|'[^']*'")


@dataclass
class Loop:
    """The app as served, on a migrated SQLite file, with throughput.py's study and ``clients``
    participants joined: ``drive(n)`` has each of them do ``n`` answer pairs, concurrently."""

    db: Any
    drive: Callable[[int], None]
    on_loop: Callable[[Callable[[], None]], None]
    """Call a function on the thread that runs the app's event loop."""


@contextmanager
def participants_loop(root: Path, *, clients: int) -> Iterator[Loop]:
    """The loop of the code at ``root`` (its modules imported from there)."""
    sys.path[:0] = [str(root), str(root / "benchmarks")]
    from edge import RESPONSES, TASK, call  # the checkout's own: imported from root
    from fastapi.testclient import TestClient
    from throughput import participant_study

    from server.app import create_app
    from server.migrate import upgrade
    from server.settings import Settings

    url = f"sqlite:///{tempfile.mkdtemp()}/units.sqlite"
    upgrade(url)
    app = create_app(Settings(database_url=url, admin_token="units", background_worker=False,
                                  join_rate_per_address="1000000/minute"))
    ids = itertools.count()
    with TestClient(app) as client:
        admin = {"Authorization": "Bearer units"}
        created = client.post("/api/v1/admin/studies", json=participant_study("units", clients), headers=admin)
        assert created.status_code == 201, created.text
        tokens = [client.post("/api/v1/studies/units/participants", json={"consent": True}).json()["token"]
                  for _ in range(clients)]  # fmt: skip

        async def participant(token: str, n: int) -> None:
            headers = {"Authorization": f"Bearer {token}", "content-type": "application/json"}
            for _ in range(n):
                status, body = await call(app, "GET", TASK, headers)
                assert status == 200, body
                task = json.loads(body)["task"]
                answer = {"response_id": f"units-{next(ids):08d}", "task_id": task["id"], "goal": 0}
                status, body = await call(app, "POST", RESPONSES, headers, json.dumps(answer).encode())
                assert status == 200, body

        async def pairs(n: int) -> None:
            await asyncio.gather(*(participant(token, n) for token in tokens))

        async def on_loop(function: Callable[[], None]) -> None:
            function()

        yield Loop(db=app.state.db, drive=lambda n: client.portal.call(pairs, n),
                   on_loop=lambda function: client.portal.call(on_loop, function))  # fmt: skip


def measure(root: Path, *, clients: int, pairs: int, rounds: int) -> dict[str, Any]:
    """The rounds' CPU per pair (µs) and the statements per pair by kind, of the code at ``root``."""
    from sqlalchemy import event

    counting: collections.Counter[str] | None = None

    def trace(statement: str) -> None:
        if counting is not None:
            counting[_LITERALS.sub("#", " ".join(statement.split()))[:90]] += 1

    with participants_loop(root, clients=clients) as loop:
        db = loop.db

        def traced(connection: Any, _record: Any) -> None:
            connection.set_trace_callback(trace)

        def connect_anew() -> None:  # the next group connects anew (traced, or not)
            db._discard_the_loop_connection()
            db.engine.dispose()

        event.listen(db.engine, "connect", traced)
        connect_anew()
        loop.drive(pairs)  # warm-up: caches, the learners kept, the statement cache
        counting = collections.Counter()
        loop.drive(pairs)
        counted, counting = counting, None
        event.remove(db.engine, "connect", traced)  # the CPU rounds run untraced
        connect_anew()
        loop.drive(1)
        cpu = []
        for _ in range(rounds):
            start = time.process_time()
            loop.drive(pairs)
            cpu.append((time.process_time() - start) / (pairs * clients) * 1e6)
    n = pairs * clients
    return {"cpu_us": cpu, "statements": {kind: count / n for kind, count in counted.most_common()}}


def checkouts(against: Path | None) -> dict[str, Path]:
    """This checkout, and the one ``--against`` names: what a side-by-side run measures."""
    return {"this": ROOT} if against is None else {"this": ROOT, "against": against.resolve()}


def _one(root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """``measure`` in a fresh process of the checkout at ``root``."""
    command = [sys.executable, str(Path(__file__).resolve()), "--root", str(root), "--json", "--clients",
               str(args.clients), "--pairs", str(args.pairs), "--rounds", str(args.rounds)]  # fmt: skip
    done = subprocess.run(command, cwd=root, capture_output=True, text=True, check=True)
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--pairs", type=int, default=30, help="answer pairs per participant and round")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--against", type=Path, help="another checkout, measured in alternation")
    parser.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--collect", type=Path, help=argparse.SUPPRESS)  # instructions.py's runs
    args = parser.parse_args()
    if args.collect is not None:  # instructions.py: callgrind counts --pairs pairs, after a warm-up
        import ctypes

        collector = ctypes.CDLL(str(args.collect))
        with participants_loop(args.root, clients=args.clients) as loop:
            loop.drive(COUNTING_WARM_UP_PAIRS)
            loop.on_loop(collector.legibility_toggle_collect)  # callgrind counts per thread: the loop's
            loop.drive(args.pairs)
            loop.on_loop(collector.legibility_toggle_collect)
        return
    if args.json:  # one process's measurement, for --against
        print(json.dumps(measure(args.root, clients=args.clients, pairs=args.pairs, rounds=args.rounds)))
        return
    roots = checkouts(args.against)
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in roots}
    for _ in range(1 if args.against is None else 3):
        for name, root in roots.items():
            results[name].append(_one(root, args))
    print(f"{args.clients} participants x {args.pairs} answer pairs a round, {args.rounds} rounds after a warm-up")
    best = {}
    for name, root in roots.items():
        cpu = [c for r in results[name] for c in r["cpu_us"]]
        best[name] = min(cpu)
        statements = results[name][0]["statements"]
        print(f"\n{name} ({root}): CPU per answer pair best {best[name]:.0f} us, median {sorted(cpu)[len(cpu) // 2]:.0f} us;"
              f" {sum(statements.values()):.2f} statements per pair")  # fmt: skip
        for kind, per_pair in statements.items():
            print(f"  {per_pair:5.2f}  {kind}")
    if args.against is not None:
        print(f"\nthis / against, best CPU per pair: {best['this'] / best['against']:.2f}")


if __name__ == "__main__":
    main()
