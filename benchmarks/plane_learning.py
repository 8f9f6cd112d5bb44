"""A learning study on a plane trained by `legibility bots`, end to end: runs reaching, mean lambda.

One `legibility serve` on a fresh SQLite database, one learning study on the plane of
docs/plane.md (a 10 x 10 field, a square obstacle, two goals) at lattice resolution 1, three
conditions side by side in it: a human condition with the paper's every-step strategy, a
human condition with the learned strategy (a guess budget), and Q-OBS-P (simulated, the
human conditions' fallback). Boltzmann bots of rationality 4 on the method's inference
(`legibility bots`, no lapse) answer whatever the server asks; the script then prints each
run's outcome (its final greedy rollout: reached, lambda, length) and per condition the runs
reaching the target and their mean lambda.

    python benchmarks/plane_learning.py [--runs 4] [--episodes 120] [--participants 70] \\
        [--tasks 100] [--budget 400]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "plane-learning-benchmark-admin-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}

SQUARE = {"kind": "plane", "name": "square", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]],
          "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}  # fmt: skip


def config(args: argparse.Namespace) -> dict:
    return {
        "kind": "learning", "slug": "plane-bench", "environment": SQUARE, "resolution": 1.0,
        "episodes": args.episodes, "seed": 3, "tasks_per_participant": args.tasks,
        "participant_quota": args.participants,
        "conditions": [
            {"name": "human every-step", "observer": "human", "runs": args.runs},
            {"name": "human learned", "observer": "human", "runs": args.runs, "strategy": "learned",
             "guess_budget": args.budget},
            {"observer": "Q-OBS-P", "runs": args.runs},
        ],
        "human_feedback": {"round_guesses": 50},
    }  # fmt: skip


@contextmanager
def serve(folder: str) -> Iterator[str]:
    """A `legibility serve` on a fresh SQLite file (the join limits out of the way: every bot
    joins from this machine); its base URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    limits = {f"LEGIBILITY_{kind}_RATE_PER_{scope}": "1000000/minute"
              for kind in ("JOIN", "REFUSAL") for scope in ("ADDRESS", "STUDY")}  # fmt: skip
    server = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--db", f"sqlite:///{folder}/bench.sqlite", "--port", str(port)],
        cwd=ROOT, env={**os.environ, "LEGIBILITY_ADMIN_TOKEN": TOKEN, **limits}, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{base}/api/v1/health").status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        yield base
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def settled(base: str, *, timeout: float = 600) -> list[dict]:
    """The runs once the simulated ones are done and the learned ones hold a final rollout."""
    deadline = time.monotonic() + timeout
    while True:
        runs = httpx.get(f"{base}/api/v1/admin/studies/plane-bench", headers=ADMIN, timeout=60).json()["runs"]
        if time.monotonic() > deadline or all(r["final_reached"] is not None or r["status"] == "waiting" for r in runs):
            return runs
        time.sleep(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=120)
    parser.add_argument("--participants", type=int, default=70)
    parser.add_argument("--tasks", type=int, default=100)
    parser.add_argument("--budget", type=int, default=400)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder, serve(folder) as base:
        created = httpx.post(f"{base}/api/v1/admin/studies", json=config(args), headers=ADMIN, timeout=120)
        created.raise_for_status()
        started = time.monotonic()
        bots = subprocess.run(
            [sys.executable, "-m", "cli.main", "bots", "--url", base, "--study", "plane-bench",
             "--participants", str(args.participants), "--rationality", "4", "--lapse", "0", "--not-pilot", "--json"],
            cwd=ROOT, capture_output=True, text=True, check=True, env={**os.environ, "LEGIBILITY_ADMIN_TOKEN": TOKEN},
        )  # fmt: skip
        answered = json.loads(bots.stdout)["answered"]
        print(f"{args.participants} bots answered {answered} tasks in {time.monotonic() - started:.0f} s")
        runs = settled(base)
    print("condition            run  status    episode  human  reached  lambda  length")
    for r in runs:
        lam = "-" if r["final_legibility"] is None else f"{r['final_legibility']:.3f}"
        length = "-" if r["final_length"] is None else f"{r['final_length']:.2f}"
        print(f"{r['condition']:<20} {r['index']:>3}  {r['status']:<8} {r['episode']:>8} {r['human_feedback']:>6}"
              f"  {r['final_reached']!s:>7}  {lam:>6}  {length:>6}")  # fmt: skip
    for name in dict.fromkeys(r["condition"] for r in runs):
        mine = [r for r in runs if r["condition"] == name]
        reached = [r["final_legibility"] for r in mine if r["final_reached"]]
        mean = f"{sum(reached) / len(reached):.3f}" if reached else "-"
        print(f"{name}: {len(reached)} of {len(mine)} runs reach the target, mean lambda {mean}")


if __name__ == "__main__":
    main()
