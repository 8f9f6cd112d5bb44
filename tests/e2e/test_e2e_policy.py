"""End to end, policy shaping from people's guesses: `legibility serve` + `legibility bots` over
real HTTP, per-step and learned; each run's Delta table is stored with its state and replays
exactly, and the dashboard and the export name each condition's form and its C."""

from __future__ import annotations

import base64
import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pandas as pd
import pytest
from sqlalchemy import select

from legibility.environment import get_preset
from legibility.human_model import boltzmann_table
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from server.db import Database
from server.models import Condition, Feedback, ModelVersion, Response, Run, Snippet
from server.runs.learned import replay_condition
from server.runs.service import replay_feedback
from server.studies.configs_schema import LearningStudyConfig
from tests.factories import ADMIN, ROOT
from tests.servers import Server, free_port, wait_for_runs

ENV = get_preset("env1")
PER_STEP = {
    "kind": "learning", "slug": "policy-steps", "environment": "env1", "episodes": 2, "seed": 4,
    "conditions": [{"observer": "human", "runs": 2, "shaping": "policy"}, {"observer": "Q-OBS-P", "runs": 2}],
    "human_feedback": {"judged_episodes": [0], "guesses_per_snippet": 2, "lease_seconds": 5,
                       "max_snippet_cells": 8},
    "tasks_per_participant": 10_000,
}  # fmt: skip
LEARNED = {
    "kind": "learning", "slug": "policy-learned", "environment": "env1", "episodes": 30, "seed": 2,
    "parameters": {"shaping": "policy", "consistency": 0.7},
    "conditions": [{"observer": "human", "runs": 3, "strategy": "learned", "guess_budget": 24},
                   {"observer": "Q-OBS-P", "runs": 2, "shaping": "cost"}],
    "human_feedback": {"round_guesses": 12, "guesses_per_query": 3, "max_snippet_cells": 12, "lease_seconds": 5},
    "tasks_per_participant": 10_000,
}  # fmt: skip


@pytest.fixture
def server(tmp_path):
    servers: list[Server] = []

    def make(study: dict) -> Server:
        s = Server(f"sqlite:///{tmp_path / 'policy.sqlite'}", free_port())
        servers.append(s)
        s.start()
        response = httpx.post(f"{s.base}/api/v1/admin/studies", json=study, headers=ADMIN, timeout=30)
        assert response.status_code == 201, response.text
        return s

    yield make
    for s in servers:
        s.stop()


def run_bots(base: str, slug: str, record: Path) -> dict:
    bots = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", base, "--study", slug, "--participants", "3",
         "--record", str(record), "--patience", "60", "--rationality", "1.5", "--lapse", "0.05", "--json",
         "--not-pilot"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bots.returncode == 0, bots.stderr
    result: dict = json.loads(record.read_text())
    assert result["errors"] == 0 and result["answered"] > 0
    return result


def estimated_consistency(db: Database, condition: str) -> tuple[float, int]:
    """The share of the condition's counted guesses naming the most likely goal of the method's
    inference, where one goal is the most likely (computed here from the stored answers)."""
    table = boltzmann_table(ENV, 1.0, 0.0)
    with db.transaction() as session:
        cid = session.scalar(select(Condition.id).where(Condition.name == condition))
        rows = session.execute(
            select(Snippet.cells, Response.goal, Snippet.run_id, Snippet.condition_id)
            .join(Response, Response.snippet_id == Snippet.id).where(Response.counted.is_(True))
        ).all()
        runs = set(session.scalars(select(Run.id).where(Run.condition_id == cid)))
    agree = counted = 0
    for cells, goal, run_id, condition_id in rows:
        if run_id not in runs and condition_id != cid:
            continue
        p = table[ENV.index(tuple(cells[-1]))]
        if (p >= p.max() - 1e-12).sum() == 1:
            counted += 1
            agree += int(np.argmax(p) == goal)
    return agree / counted, counted


def export_conditions(server: Server, slug: str) -> pd.DataFrame:
    response = httpx.get(f"{server.base}/api/v1/admin/studies/{slug}/export", params={"format": "zip"},
                         headers=ADMIN, timeout=30)  # fmt: skip
    assert response.status_code == 200
    with zipfile.ZipFile(io.BytesIO(response.content)) as z:
        return pd.read_csv(z.open("conditions.csv"))


def test_people_label_the_steps_of_a_per_step_policy_condition_and_the_runs_replay(server, tmp_path):
    srv = server(PER_STEP)
    config = httpx.get(f"{srv.base}/api/v1/admin/studies/policy-steps/config", headers=ADMIN).json()
    # Q-OBS-P names no form: a simulated observer's best measured one, policy, stored
    assert [c["shaping"] for c in config["conditions"]] == ["policy", "policy"]
    run_bots(srv.base, "policy-steps", tmp_path / "bots.json")
    progress = wait_for_runs(srv, "policy-steps")
    db = Database(srv.url)
    fallback = make_observer("Q-OBS-P")
    with db.transaction() as session:
        human = session.scalars(select(Run).join(Condition).where(Condition.observer == "human")).all()
        stored = [(json.loads(r.state), [(f.o_hat, f.guesses, f.source) for f in session.scalars(
            select(Feedback).where(Feedback.run_id == r.id).order_by(Feedback.seq))]) for r in human]  # fmt: skip
    people = 0
    for state, rows in stored:
        assert state["params"]["shaping"] == "policy" and "delta" in state
        o_hats, guesses = [o for o, _, _ in rows], [n for _, n, _ in rows]
        people += sum(1 for _, n, s in rows if s == "participant" and n == 2)
        replayed = replay_feedback(state, o_hats, guesses=guesses, fallback=fallback)
        assert np.array_equal(replayed.q.ravel(), np.frombuffer(base64.b64decode(state["q"]), dtype="<f8"))
        assert replayed.to_state()["delta"] == state["delta"]
        # people's labels are in it: as if the fallback had answered every step, Delta differs
        as_model = replay_feedback(state, o_hats, guesses=[0] * len(rows), fallback=fallback)
        assert as_model.to_state()["delta"] != state["delta"] or not any(guesses)
    assert people > 0
    forms = {c["condition"]: c for c in progress["conditions"]}
    assert forms["human"]["shaping"] == "policy" and forms["human"]["consistency"] == LearningParameters().consistency
    assert forms["Q-OBS-P"]["shaping"] == "policy" and forms["Q-OBS-P"]["consistency"] == LearningParameters().consistency
    share, counted = estimated_consistency(db, "human")
    db.dispose()
    assert forms["human"]["estimated_consistency"] == pytest.approx(share)
    assert forms["human"]["consistency_guesses"] == counted > 0
    table = export_conditions(srv, "policy-steps").set_index("condition")
    assert table.loc["human", "shaping"] == "policy" and table.loc["Q-OBS-P", "shaping"] == "policy"
    assert table.loc["human", "estimated_consistency"] == pytest.approx(share)


def test_a_learned_policy_condition_keeps_its_delta_with_its_state_and_replays_exactly(server, tmp_path):
    srv = server(LEARNED)
    run_bots(srv.base, "policy-learned", tmp_path / "bots.json")
    progress = wait_for_runs(srv, "policy-learned")
    db = Database(srv.url)
    with db.transaction() as session:
        versions = session.scalars(select(ModelVersion).order_by(ModelVersion.version)).all()
        last = {c.name: getattr(versions[-1], c.name) for c in ModelVersion.__table__.columns}
        runs = session.scalars(select(Run).where(Run.condition_id == versions[0].condition_id).order_by(Run.index))
        states = [json.loads(r.state) for r in runs]
    assert last["n_guesses"] == 24
    config = LearningStudyConfig.model_validate(LEARNED)
    _, trained = replay_condition(env=config.env(), config=config, condition=config.conditions[0], version=last)
    assert trained.delta is not None
    for state, q, delta in zip(states, trained.q, trained.delta, strict=True):
        assert state["params"]["shaping"] == "policy" and state["params"]["consistency"] == 0.7
        assert np.array_equal(np.frombuffer(base64.b64decode(state["q"]), dtype="<f8"), q.ravel())
        assert state["delta"] == [int(d) for d in np.asarray(delta).ravel()] and any(state["delta"])
    forms = {c["condition"]: c for c in progress["conditions"]}
    assert forms["human"]["shaping"] == "policy" and forms["human"]["consistency"] == 0.7
    assert forms["Q-OBS-P"]["shaping"] == "cost" and forms["Q-OBS-P"]["consistency"] is None
    share, counted = estimated_consistency(db, "human")
    db.dispose()
    assert forms["human"]["estimated_consistency"] == pytest.approx(share) and counted > 0
    table = export_conditions(srv, "policy-learned").set_index("condition")
    assert table.loc["human", "consistency"] == 0.7 and table.loc["human", "consistency_guesses"] == counted
