"""End to end, the learned strategy: `legibility serve` + `legibility bots` over real HTTP,
with several workers and through a SIGKILL; the runs equal an offline replay of the stored
model versions."""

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

from server.db import Database
from server.models import ModelVersion, Response, Run, Snippet
from server.runs.learned import replay_condition
from server.studies.configs_schema import LearningStudyConfig
from tests.factories import ADMIN, ROOT
from tests.servers import Server, free_port, wait_for_runs

BUDGET = 60
STUDY = {
    "kind": "learning", "slug": "learned-e2e", "environment": "env2", "episodes": 60, "seed": 5,
    "parameters": {"shaping": "cost"},
    "conditions": [{"observer": "human", "runs": 6, "strategy": "learned", "guess_budget": BUDGET},
                   {"observer": "Q-OBS-P", "runs": 2}],
    "human_feedback": {"round_guesses": 20, "guesses_per_query": 4, "lease_seconds": 5},
    "tasks_per_participant": 10_000,
}  # fmt: skip


def start_bots(base: str, record: Path, participants: int = 6) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "cli.main", "bots", "--url", base, "--study", STUDY["slug"], "--participants",
         str(participants), "--record", str(record), "--patience", "60", "--rationality", "1.5", "--lapse",
         "0.05", "--json", "--not-pilot"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


@pytest.fixture
def server(tmp_path):
    servers: list[Server] = []

    def make(workers: int = 1, study: dict | None = None) -> Server:
        s = Server(f"sqlite:///{tmp_path / 'learned.sqlite'}", free_port(), workers)
        servers.append(s)
        s.start()
        response = httpx.post(f"{s.base}/api/v1/admin/studies", json=study or STUDY, headers=ADMIN, timeout=30)
        assert response.status_code == 201, response.text
        return s

    yield make
    for s in servers:
        s.stop()


def check(url: str, acknowledged: list[str], study: dict | None = None) -> None:
    """The budget spent exactly, every acknowledged answer stored once, the runs equal to a replay."""
    db = Database(url)
    with db.transaction() as session:
        versions = session.scalars(select(ModelVersion).order_by(ModelVersion.version)).all()
        rows = [{c.name: getattr(v, c.name) for c in ModelVersion.__table__.columns} for v in versions]
        learned_id = versions[0].condition_id
        runs = session.scalars(select(Run).where(Run.condition_id == learned_id).order_by(Run.index)).all()
        states = [json.loads(r.state) for r in runs]
        assert {r.status for r in runs} == {"done"}
        stored = session.scalars(select(Response.response_id)).all()
        asked = session.scalar(
            select(func.sum(Snippet.guesses)).where(Snippet.condition_id == learned_id)
        )
    db.dispose()
    assert len(stored) == len(set(stored)) and not set(acknowledged) - set(stored)
    study = study or STUDY
    budget = study["conditions"][0]["guess_budget"]
    assert asked == budget and rows[-1]["n_guesses"] == budget
    assert [r["version"] for r in rows] == list(range(len(rows)))  # no version written twice
    config = LearningStudyConfig.model_validate(study)
    model, trained = replay_condition(env=config.env(), config=config, condition=config.conditions[0],
                                      version=rows[-1])  # fmt: skip
    assert model is not None and model.parameters == rows[-1]["parameters"]
    for state, q in zip(states, trained.q, strict=True):
        assert np.array_equal(np.frombuffer(base64.b64decode(state["q"]), dtype="<f8"), q.ravel())


def test_bots_drive_a_learned_condition_to_its_budget_with_two_workers(server, tmp_path):
    srv = server(2)
    record = tmp_path / "bots.json"
    bots = start_bots(srv.base, record)
    _, err = bots.communicate(timeout=300)
    assert bots.returncode == 0, err
    result = json.loads(record.read_text())
    assert result["statuses"] == {"done": 6} and result["errors"] == 0
    assert result["answered"] == BUDGET
    # between rounds people wait, but never long: a refit and retrain take well under a second
    longest = max(b["longest_wait_s"] for b in result["bots"])
    streak = max(b["longest_wait_streak"] for b in result["bots"])
    print(f"longest wait between tasks: {longest:.2f} s, {streak} wait answers in a row")
    assert longest < 8 and streak <= 3
    wait_for_runs(srv, "learned-e2e")
    check(srv.url, [rid for bot in result["bots"] for rid in bot["acknowledged"]])


def test_sigkill_mid_learned_study_loses_nothing(server, tmp_path):
    srv = server()
    record = tmp_path / "bots.json"
    bots = start_bots(srv.base, record)
    db = Database(srv.url)
    deadline = time.monotonic() + 60
    at_kill = 0
    while time.monotonic() < deadline and at_kill < 25:  # into the second round
        with db.transaction() as session:
            at_kill = session.scalar(select(func.count()).select_from(Response))
        time.sleep(0.05)
    srv.kill()
    db.dispose()
    time.sleep(1.0)
    srv.start()
    _, err = bots.communicate(timeout=300)
    assert bots.returncode == 0, err
    wait_for_runs(srv, "learned-e2e")
    result = json.loads(record.read_text())
    assert result["statuses"] == {"done": 6} and result["answered"] > at_kill
    check(srv.url, [rid for bot in result["bots"] for rid in bot["acknowledged"]])


def test_two_bots_finish_a_condition_that_asks_four_people_per_query(server, tmp_path):
    """Fewer people than a query asks for: they are given other prefixes instead of waiting."""
    budget = 24
    study = {**STUDY, "conditions": [{**STUDY["conditions"][0], "guess_budget": budget}, STUDY["conditions"][1]],
             "human_feedback": {**STUDY["human_feedback"], "guesses_per_query": 4, "round_guesses": 12}}  # fmt: skip
    srv = server(1, study)
    record = tmp_path / "bots.json"
    bots = start_bots(srv.base, record, participants=2)
    _, err = bots.communicate(timeout=300)
    assert bots.returncode == 0, err
    result = json.loads(record.read_text())
    assert result["statuses"] == {"done": 2} and result["errors"] == 0 and result["answered"] == budget
    streak = max(b["longest_wait_streak"] for b in result["bots"])
    assert streak <= 3, f"{streak} wait answers in a row"
    wait_for_runs(srv, "learned-e2e")
    check(srv.url, [rid for bot in result["bots"] for rid in bot["acknowledged"]], study=study)
