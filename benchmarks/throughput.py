"""Closed-loop throughput of the participant loop, side by side with a bare FastAPI app.

    python benchmarks/throughput.py [--clients 32] [--seconds 15] [--rounds 3]
        [--cases sqlite1 sqlite2 postgres4 background] [--postgres-url URL] [--profile DIR]
        [--against DIR]

Each case starts a server (a real `legibility serve`, and the bare app written
below, on the same database kind and worker count), lets ``--clients``
closed-loop clients (aiohttp, one process, no think time) each do GET task +
POST response as fast as answers come back, and prints for both servers
answers/s, GET and submit p50/p99, the server's CPU per request (its
processes, from /proc) and the project's ratios to the bare app. A case runs
``--rounds`` rounds of both, each server and database fresh, the project first
in one round and the bare app first in the next; the table pools the rounds
(CPU and requests summed) and, over more than one, each round's CPU ratio is
printed after it: on these VMs one round's ratio moves by a third between
identical rounds.

* ``sqlite1``: SQLite file, one uvicorn worker; ``sqlite2``: two workers.
* ``postgres4``: PostgreSQL (``--postgres-url``, a fresh database created in
  it and dropped after), four workers; the per-core figure is answers per
  second of server CPU.
* ``background``: ``--bg-clients`` participants with ``--bg-think-ms`` think
  time answer for ``--seconds``, once alone and once while a simulated study of
  6 runs x 3,000 episodes trains in the same server; their submit p99s and ratio.

The bare app: a JSON GET and a POST whose pydantic body is committed as a row
(SQLite WAL with synchronous=NORMAL, or PostgreSQL) - the floor any such
server pays for HTTP, validation and one commit.

``--against DIR``: instead of the cases, this checkout's project server and the one of the
checkout at DIR (e.g. ``git worktree add /tmp/before <commit>``, with its compiled kernel or
``make install``), served at the same time on one shared core, ``--rounds`` rounds: the ratio of
their CPU per request, for a change of a few percent that sequential rounds cannot resolve.

``--profile DIR`` records the project server of the first case with py-spy
(all threads, native frames off) into DIR/profile.txt (top functions) and
DIR/profile.svg.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
import httpx
import numpy as np
from pydantic import BaseModel

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "throughput-benchmark-admin-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
WARM_UP_SECONDS = 3.0


# --------------------------------------------------------------------- the bare app
class Answer(BaseModel):
    response_id: str
    task_id: str
    goal: int
    response_time_ms: float | None = None


def create_bare_app() -> Any:
    """One JSON GET, one POST that commits its body as a row (uvicorn factory)."""
    from fastapi import FastAPI

    url = os.environ["BARE_DATABASE"]
    app = FastAPI()
    if url.startswith("postgresql"):
        import psycopg

        conn: Any = psycopg.connect(url.replace("postgresql+psycopg://", "postgresql://"), autocommit=True)
        insert = "INSERT INTO bare_answers (response_id, task_id, goal, at) VALUES (%s, %s, %s, %s)"
    else:
        conn = sqlite3.connect(url, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("PRAGMA busy_timeout=30000")
        insert = "INSERT INTO bare_answers (response_id, task_id, goal, at) VALUES (?, ?, ?, ?)"

    @app.get("/bare/task")
    async def task() -> dict[str, Any]:
        cells = [[8, 4], [7, 4], [6, 4], [5, 4]]
        return {"status": "task", "task": {"id": uuid.uuid4().hex, "cells": cells, "goals": [0, 1]}}

    @app.post("/bare/responses")
    async def respond(answer: Answer) -> dict[str, Any]:
        # one autocommitted statement: a transaction with its commit, as the project's
        conn.execute(insert, (answer.response_id, answer.task_id, answer.goal, time.time()))
        return {"status": "stored", "response_id": answer.response_id}

    return app


def _bare_schema(url: str) -> None:
    ddl = "CREATE TABLE IF NOT EXISTS bare_answers (response_id TEXT PRIMARY KEY, task_id TEXT, goal INTEGER, at REAL)"
    if url.startswith("postgresql"):
        import psycopg

        with psycopg.connect(url.replace("postgresql+psycopg://", "postgresql://"), autocommit=True) as conn:
            conn.execute(ddl)
    else:
        with sqlite3.connect(url) as conn:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(ddl)


# ------------------------------------------------------------------------ servers
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and its children (uvicorn workers), from /proc."""
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(entry.name) == pid or int(fields[1]) == pid:
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


@dataclass
class Server:
    command: list[str]
    env: dict[str, str]
    port: int
    proc: subprocess.Popen[bytes] | None = None
    root: Path = ROOT
    """The checkout whose code it runs (``python -m`` imports from the working folder)."""

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, health: str) -> None:
        self.proc = subprocess.Popen(
            self.command, cwd=self.root, env={**os.environ, **self.env},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        for _ in range(600):
            try:
                if httpx.get(f"{self.base}{health}", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError(f"server did not start: {self.command}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=30)


#: Every benchmark client joins from this machine's one address: the join and refusal limits,
#: which a real recruitment spreads over one address a person, raised out of the way.
ONE_ADDRESS_LIMITS = {
    f"LEGIBILITY_{kind}_RATE_PER_{scope}": "1000000/minute"
    for kind in ("JOIN", "REFUSAL") for scope in ("ADDRESS", "STUDY")
}  # fmt: skip


def project_server(url: str, workers: int, *, root: Path = ROOT, pinned: bool = False) -> Server:
    """``pinned``: on the first core alone (``--against``: the two servers share it)."""
    port = free_port()
    command = [sys.executable, "-m", "cli.main", "serve", "--db", url, "--port", str(port),
               "--workers", str(workers)]  # fmt: skip
    if pinned:
        command = ["taskset", "--cpu-list", "0", *command]  # taskset execs it: the same pid
    return Server(command, {"LEGIBILITY_ADMIN_TOKEN": TOKEN, **ONE_ADDRESS_LIMITS}, port, root=root)


def bare_server(url: str, workers: int) -> Server:
    _bare_schema(url)
    port = free_port()
    command = [sys.executable, "-m", "uvicorn", "throughput:create_bare_app", "--factory", "--port", str(port),
               "--workers", str(workers), "--log-level", "warning", "--no-access-log"]  # fmt: skip
    env = {"BARE_DATABASE": url, "PYTHONPATH": str(ROOT / "benchmarks")}
    return Server(command, env, port)


# ------------------------------------------------------------------------ clients
@dataclass
class Stats:
    answers: int = 0
    requests: int = 0
    errors: list[str] = field(default_factory=list)
    get_ms: list[float] = field(default_factory=list)
    post_ms: list[float] = field(default_factory=list)
    acknowledged: list[str] = field(default_factory=list)
    cpu: float = 0.0
    seconds: float = 0.0


async def _client(
    http: aiohttp.ClientSession, paths: tuple[str, str], headers: dict[str, str], *,
    stats: Stats, measuring: asyncio.Event, stop: asyncio.Event, think: float,
) -> None:  # fmt: skip
    task_path, answer_path = paths
    while not stop.is_set():
        t0 = time.perf_counter()
        async with http.get(task_path, headers=headers) as got:
            state = await got.json()
        t1 = time.perf_counter()
        if got.status != 200 or state.get("status") != "task":
            stats.errors.append(f"task {got.status} {str(state)[:80]}")
            await asyncio.sleep(float(state.get("retry_after", 0.5)) if isinstance(state, dict) else 0.5)
            continue
        if think:
            await asyncio.sleep(think)
        response_id = uuid.uuid4().hex
        body = {"response_id": response_id, "task_id": state["task"]["id"], "goal": 0, "response_time_ms": 900.0}
        t2 = time.perf_counter()
        async with http.post(answer_path, json=body, headers=headers) as sent:
            await sent.read()
        t3 = time.perf_counter()
        if not measuring.is_set():
            continue
        stats.requests += 2
        stats.get_ms.append(1000 * (t1 - t0))
        stats.post_ms.append(1000 * (t3 - t2))
        if sent.status == 200:
            stats.answers += 1
            stats.acknowledged.append(response_id)
        else:
            stats.errors.append(f"submit {sent.status}")


async def _drive(server: Server, tokens: list[str] | None, *, clients: int, seconds: float, think: float) -> Stats:
    stats, measuring, stop = Stats(), asyncio.Event(), asyncio.Event()
    paths = (
        ("/api/v1/participant/task", "/api/v1/participant/responses")
        if tokens is not None
        else ("/bare/task", "/bare/responses")
    )
    connector = aiohttp.TCPConnector(limit=clients + 4)
    timeout = aiohttp.ClientTimeout(total=60)
    async with aiohttp.ClientSession(server.base, connector=connector, timeout=timeout) as http:
        headers = [{"Authorization": f"Bearer {t}"} for t in tokens] if tokens else [{}] * clients
        jobs = [
            asyncio.create_task(
                _client(http, paths, h, stats=stats, measuring=measuring, stop=stop, think=think)
            )
            for h in headers
        ]
        await asyncio.sleep(WARM_UP_SECONDS)
        assert server.proc is not None
        cpu0, t0 = cpu_seconds(server.proc.pid), time.perf_counter()
        measuring.set()
        await asyncio.sleep(seconds)
        measuring.clear()
        stats.cpu, stats.seconds = cpu_seconds(server.proc.pid) - cpu0, time.perf_counter() - t0
        stop.set()
        await asyncio.gather(*jobs, return_exceptions=True)
    return stats


def join_participants(base: str, slug: str, n: int) -> list[str]:
    tokens = []
    for i in range(n):
        joined = httpx.post(f"{base}/api/v1/studies/{slug}/participants",
                            json={"consent": True, "PROLIFIC_PID": f"tput-{slug}-{i}"}, timeout=30)  # fmt: skip
        joined.raise_for_status()
        tokens.append(joined.json()["token"])
    return tokens


def create_study(base: str, config: dict[str, Any]) -> None:
    created = httpx.post(f"{base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=300)
    assert created.status_code == 201, created.text


def participant_study(slug: str, clients: int) -> dict[str, Any]:
    """Every answer resolves a snippet (one guess each), and twice as many runs as clients wait."""
    return {
        "kind": "learning", "slug": slug, "environment": "env1", "episodes": 120, "seed": 1,
        "conditions": [{"observer": "human", "runs": 2 * clients}],
        "human_feedback": {"judged_episodes": "all", "lease_seconds": 60},
        "tasks_per_participant": 10_000, "participant_quota": clients,
    }  # fmt: skip


def simulated_study(slug: str, *, runs: int = 6, episodes: int = 3000) -> dict[str, Any]:
    return {
        "kind": "learning", "slug": slug, "environment": "env1", "episodes": episodes, "seed": 2,
        "conditions": [{"observer": "Q-OBS-P", "runs": runs}], "tasks_per_participant": 1,
    }  # fmt: skip


# ------------------------------------------------------------------------ reports
def summary(stats: Stats) -> dict[str, float]:
    get, post = np.array(stats.get_ms or [np.nan]), np.array(stats.post_ms or [np.nan])
    return {
        "answers_per_s": stats.answers / stats.seconds,
        "get_p50": float(np.percentile(get, 50)), "get_p99": float(np.percentile(get, 99)),
        "submit_p50": float(np.percentile(post, 50)), "submit_p99": float(np.percentile(post, 99)),
        "cpu_ms_per_request": 1000 * stats.cpu / max(stats.requests, 1),
        "answers_per_cpu_s": stats.answers / stats.cpu if stats.cpu else float("nan"),
        "errors": len(stats.errors),
    }  # fmt: skip


def print_rows(title: str, rows: dict[str, dict[str, float]]) -> None:
    print(f"\n## {title}")
    print("| server | answers/s | GET p50 | GET p99 | submit p50 | submit p99 | CPU/request | answers per CPU-s | errors |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['answers_per_s']:,.0f} | {r['get_p50']:.1f} ms | {r['get_p99']:.1f} ms | "
            f"{r['submit_p50']:.1f} ms | {r['submit_p99']:.1f} ms | {r['cpu_ms_per_request']:.3f} ms | "
            f"{r['answers_per_cpu_s']:,.0f} | {r['errors']} |"
        )
    if "project" in rows and "bare" in rows:
        p, b = rows["project"], rows["bare"]
        print(
            f"project / bare: answers/s {p['answers_per_s'] / b['answers_per_s']:.2f}, "
            f"CPU per request {p['cpu_ms_per_request'] / b['cpu_ms_per_request']:.2f} x, "
            f"submit p99 {p['submit_p99'] / b['submit_p99']:.2f} x"
        )
    sys.stdout.flush()


def print_rounds(title: str, rounds: list[dict[str, Stats]]) -> None:
    """The rounds pooled (CPU and requests summed over them), and each round's CPU ratio."""
    pooled = {server: _pooled(round_[server] for round_ in rounds) for server in ("project", "bare")}
    print_rows(f"{title}, {len(rounds)} round(s) pooled", {server: summary(stats) for server, stats in pooled.items()})
    if len(rounds) > 1:
        each = [summary(r["project"])["cpu_ms_per_request"] / summary(r["bare"])["cpu_ms_per_request"] for r in rounds]
        print(f"CPU per request, project / bare, each round: {', '.join(f'{ratio:.2f}' for ratio in each)}")


def lost_answers(url: str, stats: Stats) -> int:
    """How many of the answers acknowledged are not stored; a loss is also one of the run's errors."""
    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    with engine.connect() as conn:
        stored = {row[0] for row in conn.execute(text("SELECT response_id FROM responses"))}
    engine.dispose()
    lost = len(set(stats.acknowledged) - stored)
    if lost:
        stats.errors.append(f"{lost} acknowledged answers lost")
    return lost


# -------------------------------------------------------------------------- cases
def run_project(url: str, workers: int, args: argparse.Namespace, *, profile: Path | None = None) -> Stats:
    server = project_server(url, workers)
    server.start("/api/v1/health")
    spy = None
    try:
        create_study(server.base, participant_study("tput", args.clients))
        tokens = join_participants(server.base, "tput", args.clients)
        if profile is not None:
            spy = _start_profile(server, profile, args.seconds + WARM_UP_SECONDS)
        stats = asyncio.run(_drive(server, tokens, clients=args.clients, seconds=args.seconds, think=0.0))
        if spy is not None:
            spy.wait(timeout=120)
    finally:
        server.stop()
    lost = lost_answers(url, stats)
    print(f"  project: {stats.answers} answers acknowledged, {lost} lost, errors {stats.errors[:3]}")
    return stats


def run_bare(url: str, workers: int, args: argparse.Namespace) -> Stats:
    server = bare_server(url, workers)
    server.start("/docs")
    try:
        stats = asyncio.run(_drive(server, None, clients=args.clients, seconds=args.seconds, think=0.0))
    finally:
        server.stop()
    return stats


def _start_profile(server: Server, folder: Path, seconds: float) -> subprocess.Popen[bytes] | None:
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("  (py-spy is not installed: pip install py-spy; no profile)")
        return None
    assert server.proc is not None
    folder.mkdir(parents=True, exist_ok=True)
    # the uvicorn process itself (one worker): every thread, the SQLite executor included
    return subprocess.Popen(
        [spy, "record", "--pid", str(server.proc.pid), "--duration", str(int(seconds)), "--rate", "200",
         "--format", "raw", "--output", str(folder / "profile.txt"), "--nonblocking", "--gil"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def sqlite_case(workers: int, args: argparse.Namespace, folder: Path) -> None:
    def attempt(server: str, round_: int) -> Stats:
        db = folder / f"{server}-{workers}-{round_}-{uuid.uuid4().hex[:8]}.sqlite"  # a case may be repeated
        if server == "bare":
            return run_bare(str(db), workers, args)
        profile = args.profile if (args.profile and workers == 1 and round_ == 0) else None
        return run_project(f"sqlite:///{db}", workers, args, profile=profile)

    print_rounds(f"SQLite, {workers} worker(s), {args.clients} closed-loop clients", _alternated(attempt, args.rounds))


def _alternated(attempt: Callable[[str, int], Stats], rounds: int) -> list[dict[str, Stats]]:
    """``rounds`` rounds of the project and the bare app, each a fresh server and database,
    the order alternating (project first, then bare first, ...): the VM's speed drifts by
    tens of percent within minutes, and a drift then weighs on both servers alike."""
    done = []
    for round_ in range(rounds):
        order = ("project", "bare") if round_ % 2 == 0 else ("bare", "project")
        done.append({server: attempt(server, round_) for server in order})
    return done


def against_case(args: argparse.Namespace, folder: Path) -> None:
    """This checkout's server and ``--against``'s at the same time, each a fresh SQLite file and
    one worker, both pinned to the first core (where they take turns) and every client of both to
    the second: a drift of the VM's speed, which moves one sequential round by a third, weighs on
    both alike. Each round prints the two CPU times per request and their ratio. Sharing a core
    batches more requests per turn of each server than a core of its own does: the ratio is
    for comparing two versions of the project, not the project with the bare app."""
    from units import checkouts  # this folder's (units.py imports this module in a function)

    os.sched_setaffinity(0, {1})
    roots = checkouts(args.against)
    pooled: dict[str, Stats] = {name: Stats() for name in roots}
    for round_ in range(args.rounds):
        urls = {name: f"sqlite:///{folder / f'{name}-{round_}.sqlite'}" for name in roots}
        servers = {}
        try:
            for name, root in roots.items():
                servers[name] = project_server(urls[name], 1, root=root, pinned=True)
                servers[name].start("/api/v1/health")
                create_study(servers[name].base, participant_study("tput", args.clients))
            tokens = {name: join_participants(server.base, "tput", args.clients) for name, server in servers.items()}

            measured = dict(zip(roots, asyncio.run(_drive_together(servers, tokens, args)), strict=True))
        finally:
            for server in servers.values():
                server.stop()
        lost = {name: lost_answers(urls[name], stats) for name, stats in measured.items()}
        cpu = {name: summary(stats)["cpu_ms_per_request"] for name, stats in measured.items()}
        for name, stats in measured.items():
            _pool(pooled[name], stats)
        print(f"  round {round_ + 1}: this {cpu['this']:.3f} ms, against {cpu['against']:.3f} ms a request; "
              f"this / against {cpu['this'] / cpu['against']:.3f}; answers lost {lost['this']}, {lost['against']}")  # fmt: skip
    print_rows(f"Side by side on one core: this checkout and {roots['against']}, {args.rounds} round(s) pooled",
               {name: summary(stats) for name, stats in pooled.items()})  # fmt: skip
    this, against = (summary(pooled[name])["cpu_ms_per_request"] for name in roots)
    print(f"this / against, CPU per request, pooled: {this / against:.3f}")


async def _drive_together(servers: dict[str, Server], tokens: dict[str, list[str]], args: argparse.Namespace) -> list[Stats]:
    """Each server's clients, over the same seconds."""
    return await asyncio.gather(*(
        _drive(server, tokens[name], clients=args.clients, seconds=args.seconds, think=0.0)
        for name, server in servers.items()
    ))  # fmt: skip


def postgres_case(workers: int, args: argparse.Namespace) -> None:
    if not args.postgres_url:
        print("\n## PostgreSQL: skipped (no --postgres-url or LEGIBILITY_TEST_POSTGRES_URL)")
        return
    import psycopg

    admin_url = args.postgres_url.replace("postgresql+psycopg://", "postgresql://")
    name = f"tput_{uuid.uuid4().hex[:8]}"
    base = args.postgres_url.rsplit("/", 1)[0]

    def attempt(server: str, round_: int) -> Stats:
        database = f"{name}_{round_}"
        with psycopg.connect(admin_url, autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {database}")
        try:
            run = run_project if server == "project" else run_bare
            return run(f"{base}/{database}", workers, args)
        finally:
            with psycopg.connect(admin_url, autocommit=True) as conn:
                conn.execute(f"DROP DATABASE IF EXISTS {database} WITH (FORCE)")

    rounds = _alternated(attempt, args.rounds)
    print_rounds(f"PostgreSQL, {workers} worker(s), {args.clients} closed-loop clients", rounds)
    r = summary(_pooled(round_["project"] for round_ in rounds))
    print(
        f"per core: {r['answers_per_cpu_s']:,.0f} answers per second of server CPU "
        f"(uvicorn processes; PostgreSQL's own backends not counted), {os.cpu_count()} cores here"
    )


def background_case(args: argparse.Namespace, folder: Path) -> None:
    """Alone and with training, alternating for ``--bg-rounds`` rounds (a fresh database
    each): one round's p99 of ~1,200 answers moves by a third between identical runs, so
    the verdict is on the latencies of all rounds pooled."""
    pooled = {False: Stats(), True: Stats()}
    ratios = []
    for round_ in range(args.bg_rounds):
        p99 = {}
        for training in (False, True):
            url = f"sqlite:///{folder / f'background-{round_}-{training}.sqlite'}"
            server = project_server(url, 1)
            server.start("/api/v1/health")
            try:
                create_study(server.base, participant_study("tput", args.bg_clients))
                tokens = join_participants(server.base, "tput", args.bg_clients)
                started = time.perf_counter()
                if training:
                    create_study(server.base, simulated_study("simulated"))
                stats = asyncio.run(
                    _drive(server, tokens, clients=args.bg_clients, seconds=args.seconds, think=args.bg_think_ms / 1000)
                )
                note = _training_progress(server.base, started) if training else ""
            finally:
                server.stop()
            lost = lost_answers(url, stats)
            p99[training] = summary(stats)["submit_p99"]
            _pool(pooled[training], stats)
            print(f"  round {round_ + 1} {'with' if training else 'without'} training: {stats.answers} answers, "
                  f"{lost} lost, submit p99 {p99[training]:.1f} ms {note}")  # fmt: skip
        ratios.append(p99[True] / p99[False])
    rows = {"alone": summary(pooled[False]), "training 6 x 3,000 episodes": summary(pooled[True])}
    print_rows(
        f"Background training: {args.bg_clients} participants, {args.bg_think_ms:.0f} ms think time, SQLite, "
        f"1 worker, {args.bg_rounds} rounds pooled",
        rows,
    )
    alone, busy = rows["alone"], rows["training 6 x 3,000 episodes"]
    print(f"submit p99 with training / without, rounds pooled: {busy['submit_p99'] / alone['submit_p99']:.2f} "
          f"(each round: {', '.join(f'{r:.2f}' for r in ratios)})")  # fmt: skip


def _pooled(each: Iterable[Stats]) -> Stats:
    pooled = Stats()
    for stats in each:
        _pool(pooled, stats)
    return pooled


def _pool(into: Stats, stats: Stats) -> None:
    into.answers += stats.answers
    into.requests += stats.requests
    into.errors += stats.errors
    into.get_ms += stats.get_ms
    into.post_ms += stats.post_ms
    into.cpu += stats.cpu
    into.seconds += stats.seconds


def _training_progress(base: str, started: float) -> str:
    """How far the simulated study got; waits for it to finish (at most 10 minutes)."""
    checked_at_once = True
    while time.perf_counter() - started < 600:
        progress = httpx.get(f"{base}/api/v1/admin/studies/simulated", headers=ADMIN, timeout=60).json()
        done = sum(r["status"] == "done" for r in progress["runs"])
        if done == len(progress["runs"]):
            when = "by the end of the measurement, " if checked_at_once else ""
            return f"(the simulated study had finished {when}{time.perf_counter() - started:.1f} s after it was created)"
        checked_at_once = False
        time.sleep(0.5)
    return f"(the simulated study had {done} of {len(progress['runs'])} runs done after 600 s)"


def _at_least_one(text: str) -> int:
    rounds = int(text)
    if rounds < 1:
        raise argparse.ArgumentTypeError(f"expected 1 or more, got {rounds}")
    return rounds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=15.0, help="measured seconds per server (after warm-up)")
    parser.add_argument("--cases", nargs="+", default=["sqlite1", "sqlite2", "postgres4", "background"],
                        choices=["sqlite1", "sqlite2", "postgres1", "postgres2", "postgres4", "background"],
                        help="sqliteN / postgresN: N uvicorn workers")  # fmt: skip
    parser.add_argument("--postgres-url", default=os.environ.get("LEGIBILITY_TEST_POSTGRES_URL"))
    parser.add_argument("--bg-clients", type=int, default=10)
    parser.add_argument("--bg-think-ms", type=float, default=100.0)
    parser.add_argument("--bg-rounds", type=int, default=3, help="background case: alone/training rounds, pooled")
    parser.add_argument("--rounds", type=_at_least_one, default=3,
                        help="sqliteN / postgresN: rounds of both servers, alternating which goes first, pooled")
    parser.add_argument("--profile", type=Path, help="py-spy profile of the one-worker SQLite project server")
    parser.add_argument("--against", type=Path, help="another checkout: both projects served at once (no cases)")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="legibility-throughput-"))
    print(f"{os.cpu_count()} cores, Python {sys.version.split()[0]}, {args.clients} clients, "
          f"{args.seconds:.0f} s measured after {WARM_UP_SECONDS:.0f} s warm-up")  # fmt: skip
    try:
        if args.against is not None:
            against_case(args, folder)
            return
        for case in args.cases:
            if case.startswith("sqlite"):
                sqlite_case(int(case.removeprefix("sqlite")), args, folder)
            elif case.startswith("postgres"):
                postgres_case(int(case.removeprefix("postgres")), args)
            else:
                background_case(args, folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
