"""Load on the study server: concurrent simulated participants on loopback.

    python benchmarks/load.py [--bots 200] [--seconds 60] [--think-median-ms 1500]

Starts `legibility serve` (one uvicorn worker, a fresh SQLite file), creates a
learning study whose human condition has one run per bot, and lets the bots
fetch tasks and answer them for the given time. Like a person, a bot first
watches the snippet play (``--step-ms`` per step, as the web page animates
it) and then takes a log-normal decision time (median ``--think-median-ms``).
The bots arrive spread over ``--ramp-up`` seconds (0: all at once), then all
200 work together for ``--seconds``. Prints responses per second,
the latency of the submit endpoint (p50/p95/p99), errors, and checks that
every acknowledged response is in the database exactly once.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import aiohttp
import httpx
import numpy as np
from throughput import (
    cpu_seconds,  # the same /proc reading as the throughput benchmark (benchmarks/ on sys.path)
)

ROOT = Path(__file__).resolve().parents[1]

TOKEN = "load-benchmark-admin-token"




def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def participant(
    index: int,
    base: str,
    client: aiohttp.ClientSession,
    stop_at: float,
    args: argparse.Namespace,
    stats: dict,
) -> None:
    rng = random.Random(index)
    # Participants arrive spread over the ramp-up, not all in the same instant.
    await asyncio.sleep(args.ramp_up * index / max(args.bots, 1))
    async with client.post(f"{base}/api/v1/studies/load/participants",
                           json={"consent": True, "PROLIFIC_PID": f"load-{index}"}) as joined:  # fmt: skip
        headers = {"Authorization": f"Bearer {(await joined.json())['token']}"}
    loop = asyncio.get_running_loop()
    while loop.time() < stop_at:
        try:
            stats["requests"] += 1
            async with client.get(f"{base}/api/v1/participant/task", headers=headers) as got:
                if got.status != 200:
                    stats["errors"].append(f"task {got.status}")
                    continue
                state = await got.json()
            if state["status"] != "task":
                await asyncio.sleep(float(state.get("retry_after", 1.0)))
                continue
            # The guess itself does not matter for load; a model's choice would cost the client CPU.
            answer = {"goal": rng.randrange(len(state["task"]["goals"])), "response_time_ms": 1000.0}
            # Watching the snippet animate (as the web page plays it), then deciding.
            animation = args.step_ms * (len(state["task"]["cells"]) - 1) / 1000
            think = animation + math.exp(math.log(args.think_median_ms) + 0.5 * rng.gauss(0, 1)) / 1000
            await asyncio.sleep(think)
            response_id = uuid.uuid4().hex
            t0 = time.perf_counter()
            stats["requests"] += 1
            async with client.post(
                f"{base}/api/v1/participant/responses",
                json={"response_id": response_id, "task_id": state["task"]["id"], **answer},
                headers=headers,
            ) as sent:
                body = await sent.read()
            stats["latency"].append(time.perf_counter() - t0)
            stats["sent_at"].append(t0)
            if sent.status == 200:
                stats["acknowledged"].append(response_id)
            elif sent.status != 410:  # a lapsed lease is not an error
                stats["errors"].append(f"submit {sent.status} {body[:80]!r}")
        except aiohttp.ClientError as exc:
            stats["errors"].append(f"{type(exc).__name__}: {exc}")


async def drive(base: str, args: argparse.Namespace) -> dict:
    stats: dict = {"latency": [], "sent_at": [], "acknowledged": [], "errors": [], "requests": 0}
    # aiohttp: httpx's connection pool costs the client more CPU than the server uses.
    connector = aiohttp.TCPConnector(limit=args.bots + 10)
    async with aiohttp.ClientSession(connector=connector, timeout=aiohttp.ClientTimeout(total=30)) as client:
        stop_at = asyncio.get_running_loop().time() + args.ramp_up + args.seconds
        await asyncio.gather(*(participant(i, base, client, stop_at, args, stats) for i in range(args.bots)))
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--bots", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=60)
    parser.add_argument(
        "--think-median-ms", type=float, default=1500, help="decision time after the animation"
    )
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    parser.add_argument("--ramp-up", type=float, default=10.0, help="seconds over which the bots arrive")
    parser.add_argument("--step-ms", type=float, default=250, help="animation time per snippet step")
    args = parser.parse_args()

    folder = Path(tempfile.mkdtemp(prefix="legibility-load-"))
    url = f"sqlite:///{folder / 'load.sqlite'}"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    # every bot joins from this machine's one address: the join limits raised out of the way
    limits = {f"LEGIBILITY_{kind}_RATE_PER_{scope}": "1000000/minute"
              for kind in ("JOIN", "REFUSAL") for scope in ("ADDRESS", "STUDY")}  # fmt: skip
    env = {**os.environ, "LEGIBILITY_ADMIN_TOKEN": TOKEN, **limits}
    server = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--db", url, "--port", str(port), "--workers", str(args.workers)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{base}/api/v1/health").status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        study = {
            "kind": "learning", "slug": "load", "environment": "env1", "episodes": 120,
            "conditions": [{"observer": "human", "runs": args.bots}],
            "human_feedback": {"judged_episodes": "all", "lease_seconds": 60},
            "tasks_per_participant": 10_000, "participant_quota": args.bots,
        }  # fmt: skip
        created = httpx.post(
            f"{base}/api/v1/admin/studies",
            json=study,
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=120,
        )
        assert created.status_code == 201, created.text
        t0 = time.perf_counter()
        cpu0 = cpu_seconds(server.pid)
        stats = asyncio.run(drive(base, args))
        elapsed = time.perf_counter() - t0
        server_cpu = cpu_seconds(server.pid) - cpu0
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)

    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    with engine.connect() as conn:
        stored = [row[0] for row in conn.execute(text("SELECT response_id FROM responses"))]
    lost = set(stats["acknowledged"]) - set(stored)
    latency = np.array(stats["latency"]) * 1000
    print(
        f"bots {args.bots} arriving over {args.ramp_up:.0f} s, {elapsed:.1f} s, {args.step_ms:.0f} ms/step animation + {args.think_median_ms:.0f} ms median decision, {args.workers} uvicorn worker(s), SQLite"
    )
    print(
        f"responses acknowledged {len(stats['acknowledged'])}  ({len(stats['acknowledged']) / elapsed:.1f} / s)"
    )
    if len(latency):
        p50, p95, p99 = np.percentile(latency, [50, 95, 99])
        print(f"submit latency ms  p50 {p50:.1f}  p95 {p95:.1f}  p99 {p99:.1f}  max {latency.max():.1f}")
        sent = np.array(stats["sent_at"]) - min(stats["sent_at"])
        windows = [
            f"{int(w)}-{int(w) + 10}s: {np.percentile(latency[(sent >= w) & (sent < w + 10)], 99):.0f}"
            for w in range(0, int(sent.max()) + 1, 10)
            if ((sent >= w) & (sent < w + 10)).sum() > 10
        ]
        print("submit p99 per 10 s window (ms):", ", ".join(windows))
    per_request = 1000 * server_cpu / max(stats["requests"], 1)
    print(
        f"requests {stats['requests']} ({stats['requests'] / elapsed:.1f} / s), server CPU {per_request:.1f} ms each"
    )
    print(
        f"errors {len(stats['errors'])}  lost responses {len(lost)}  duplicates {len(stored) - len(set(stored))}"
    )
    for error in stats["errors"][:5]:
        print("  ", error)


if __name__ == "__main__":
    main()
