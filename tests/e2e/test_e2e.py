"""End to end: `legibility serve` (uvicorn) in a subprocess, `legibility bots` over
real HTTP, then the database checked against an offline replay of the learner."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select

from legibility.observers import make_observer
from server.db import Database
from server.models import Condition, Feedback, Response, Run
from server.runs.service import replay_feedback
from tests.factories import ADMIN, ROOT
from tests.servers import Server, free_port, wait_for_runs

STUDY = {
    "kind": "learning",
    "slug": "e2e",
    "environment": "env1",
    "episodes": 3,
    "seed": 3,
    "conditions": [{"observer": "human", "runs": 2}, {"observer": "Q-OBS-P", "runs": 1}],
    # long snippets too: this study is about durability, and it needs many answers to kill it mid-way
    "human_feedback": {"judged_episodes": "all", "every_steps": 4, "lease_seconds": 5, "max_snippet_cells": 1000},
    "tasks_per_participant": 10_000,
}


def start_bots(base: str, record: Path, participants: int = 4) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cli.main", "bots", "--url", base, "--study", "e2e", "--participants",
         str(participants), "--record", str(record), "--patience", "60", "--json", "--not-pilot"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def check_database(url: str, acknowledged: list[str]) -> None:
    """Every run equals its offline replay; every acknowledged answer is stored exactly once."""
    db = Database(url)
    with db.transaction() as session:
        runs = session.scalars(select(Run)).all()
        assert len(runs) == 3 and all(r.status == "done" for r in runs)
        for run in runs:
            o_hats = session.scalars(
                select(Feedback.o_hat).where(Feedback.run_id == run.id).order_by(Feedback.seq)
            ).all()
            state = json.loads(run.state)
            # the Q-OBS-P run is policy-shaped (its default form): its observer labels its steps
            observer = session.scalar(select(Condition.observer).where(Condition.id == run.condition_id))
            replayed = replay_feedback(state, list(o_hats), guesses=[0] * len(o_hats),
                                       fallback=make_observer("Q-OBS-P" if observer == "human" else observer))  # fmt: skip
            assert len(o_hats) == run.steps_trained == replayed.steps_trained
            assert np.array_equal(
                replayed.q.ravel(), np.frombuffer(base64.b64decode(state["q"]), dtype="<f8")
            )
            assert replayed.done
        human = session.scalar(
            select(func.count()).select_from(Feedback).where(Feedback.source == "participant")
        )
        assert human > 0
        stored = session.scalars(select(Response.response_id)).all()
    db.dispose()
    assert len(stored) == len(set(stored))
    missing = set(acknowledged) - set(stored)
    assert not missing, f"{len(missing)} acknowledged responses were lost"


@pytest.fixture
def server(tmp_path):
    url = f"sqlite:///{tmp_path / 'e2e.sqlite'}"
    servers: list[Server] = []

    def make(workers: int = 1) -> Server:
        s = Server(url, free_port(), workers)
        servers.append(s)
        s.start()
        response = httpx.post(f"{s.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN, timeout=30)
        assert response.status_code == 201, response.text
        return s

    yield make
    for s in servers:
        s.stop()


@pytest.mark.parametrize("workers", [1, 2])
def test_bots_train_a_human_condition_to_completion(server, tmp_path, workers):
    srv = server(workers)
    record = tmp_path / "bots.json"
    bots = start_bots(srv.base, record)
    _, err = bots.communicate(timeout=300)
    assert bots.returncode == 0, err
    result = json.loads(record.read_text())
    assert result["statuses"] == {"done": 4} and result["errors"] == 0
    wait_for_runs(srv, "e2e")
    acknowledged = [rid for bot in result["bots"] for rid in bot["acknowledged"]]
    assert len(acknowledged) == result["answered"] > 0
    check_database(srv.url, acknowledged)


def test_sigkill_mid_study_loses_nothing_and_applies_nothing_twice(server, tmp_path):
    srv = server()
    record = tmp_path / "bots.json"
    bots = start_bots(srv.base, record)
    db = Database(srv.url)
    deadline = time.monotonic() + 60
    at_kill = 0
    while time.monotonic() < deadline and at_kill < 40:  # let the study get going
        with db.transaction() as session:
            at_kill = session.scalar(select(func.count()).select_from(Response))
        time.sleep(0.05)
    srv.kill()
    with db.transaction() as session:
        assert session.scalar(select(func.count()).select_from(Run).where(Run.status != "done")) > 0
    db.dispose()
    time.sleep(1.0)
    srv.start()  # same database, same port: the bots retry and carry on
    _, err = bots.communicate(timeout=300)
    assert bots.returncode == 0, err
    wait_for_runs(srv, "e2e")
    result = json.loads(record.read_text())
    assert result["statuses"] == {"done": 4} and result["answered"] > at_kill
    check_database(srv.url, [rid for bot in result["bots"] for rid in bot["acknowledged"]])
