"""The default integration form, over HTTP: a new condition gets its observer's best measured
one (policy for the simulated observer learners, cost for people, paper for Q-L), stored with
the study and named by its config, its dashboard and its export; a study-level form, when
given, is every unnamed condition's; a study stored before keeps the paper's."""

from __future__ import annotations

import json

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import select, text

from legibility.engines import SessionSpec, train_sessions
from legibility.environment import PRESETS
from legibility.learner import StepLearner
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from server.app import create_app
from server.db import make_engine
from server.migrate import downgrade, upgrade
from server.models import Condition, Run
from server.runs.worker import run_once
from server.settings import Settings
from tests.factories import ADMIN, ADMIN_TOKEN, create, learning_config

EVERY_OBSERVER = [{"observer": "human", "runs": 1}, {"observer": "Q-L", "runs": 1}, {"observer": "Q-OBS-D", "runs": 1},
                  {"observer": "Q-OBS-P", "runs": 1}, {"observer": "Q-OBS-L", "runs": 1},
                  {"name": "P paper", "observer": "Q-OBS-P", "runs": 1, "shaping": "paper"}]  # fmt: skip
EXPECTED = {"human": "cost", "Q-L": "paper", "Q-OBS-D": "policy", "Q-OBS-P": "policy", "Q-OBS-L": "policy",
            "P paper": "paper"}  # fmt: skip


def _forms(client: TestClient, slug: str) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """Each condition's form as the config echo, the dashboard's JSON and the export name it."""
    config = client.get(f"/api/v1/admin/studies/{slug}/config", headers=ADMIN).json()
    echo = {c.get("name") or c["observer"]: c["shaping"] for c in config["conditions"]}
    progress = client.get(f"/api/v1/admin/studies/{slug}", headers=ADMIN).json()
    dashboard = {c["condition"]: c["shaping"] for c in progress["conditions"]}
    export = client.get(f"/api/v1/admin/studies/{slug}/export?format=json", headers=ADMIN).json()
    exported = {c["condition"]: c["shaping"] for c in export["conditions"]}
    return echo, dashboard, exported


def test_a_study_without_forms_gives_each_condition_its_observers_and_names_them(app_client):
    create(app_client, learning_config(episodes=3, conditions=EVERY_OBSERVER))
    assert _forms(app_client, "study") == (EXPECTED, EXPECTED, EXPECTED)
    # the simulated runs learn with their form: each run's learner is the batched engine's session
    db = app_client.app.state.db
    while run_once(db):
        pass
    with db.read() as session:
        runs = session.execute(select(Run, Condition).join(Condition).where(Condition.observer != "human")).all()
        learners = [(condition.name, condition.observer, run.index, StepLearner.from_json(run.state))
                    for run, condition in runs]  # fmt: skip
    assert sorted(name for name, *_ in learners) == sorted(set(EXPECTED) - {"human"})
    for name, observer, index, learner in learners:
        assert learner.done and learner.params.shaping == EXPECTED[name]
        spec = SessionSpec(PRESETS["env1"], make_observer(observer), seed=1, run=index, episodes=3,
                           params=LearningParameters(shaping=EXPECTED[name]))  # fmt: skip
        assert np.array_equal(train_sessions([spec]).q[0], learner.q), name


def test_a_study_level_form_is_every_unnamed_conditions_and_a_conditions_own_wins(app_client):
    conditions = [{"observer": "human", "runs": 1}, {"observer": "Q-OBS-P", "runs": 1},
                  {"name": "D policy", "observer": "Q-OBS-D", "runs": 1, "shaping": "policy"}]  # fmt: skip
    create(app_client, learning_config(conditions=conditions, parameters={"shaping": "paper", "beta2": 3}))
    expected = {"human": "paper", "Q-OBS-P": "paper", "D policy": "policy"}
    assert _forms(app_client, "study") == (expected, expected, expected)
    # parameters without a form: each condition its observer's, the other parameters kept
    create(app_client, learning_config("other", conditions=conditions, parameters={"beta2": 3}))
    expected = {"human": "cost", "Q-OBS-P": "policy", "D policy": "policy"}
    assert _forms(app_client, "other") == (expected, expected, expected)
    config = app_client.get("/api/v1/admin/studies/other/config", headers=ADMIN).json()
    assert config["parameters"]["beta2"] == 3.0


def test_a_study_stored_without_a_form_keeps_the_papers(database_url):
    downgrade(database_url, "0012")
    old = learning_config(slug="old", conditions=[{"observer": "Q-OBS-P", "runs": 1}])
    old["parameters"] = {"beta2": 2.0}  # what a study stored before shaping existed carried
    engine = make_engine(database_url)
    with engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO studies (id, slug, kind, config, status, pilot, completion_code, created_at) "
            "VALUES (1, 'old', 'learning', :config, 'paused', false, 'C', CURRENT_TIMESTAMP)"),
            {"config": json.dumps(old)})  # fmt: skip
        conn.execute(text("INSERT INTO conditions (id, study_id, name, observer, runs) VALUES (1, 1, 'Q-OBS-P', 'Q-OBS-P', 1)"))
    engine.dispose()
    upgrade(database_url)
    settings = Settings(database_url=database_url, admin_token=ADMIN_TOKEN, background_worker=False)
    with TestClient(create_app(settings)) as client:
        config = client.get("/api/v1/admin/studies/old/config", headers=ADMIN).json()
        assert config["parameters"] == {"beta2": 2.0, "shaping": "paper"}
        progress = client.get("/api/v1/admin/studies/old", headers=ADMIN).json()
        assert [c["shaping"] for c in progress["conditions"]] == ["paper"]
