"""The default integration form: a new condition gets the best measured one (stored with the
study), a study stored before it keeps the paper's, over HTTP."""

from __future__ import annotations

import json

from fastapi.testclient import TestClient
from sqlalchemy import text

from legibility.parameters import DEFAULT_SHAPING
from server.app import create_app
from server.db import make_engine
from server.migrate import downgrade, upgrade
from server.settings import Settings
from tests.factories import ADMIN, ADMIN_TOKEN, create, learning_config


def test_a_new_condition_without_a_form_gets_the_default_and_the_study_keeps_it(app_client):
    create(app_client, learning_config(conditions=[{"observer": "Q-OBS-P"}, {"name": "P", "observer": "Q-OBS-P",
                                                                            "shaping": "paper"}]))  # fmt: skip
    config = app_client.get("/api/v1/admin/studies/study/config", headers=ADMIN).json()
    assert DEFAULT_SHAPING == "cost" and config["parameters"]["shaping"] == "cost"
    assert [c["shaping"] for c in config["conditions"]] == ["cost", "paper"]  # the echo names each form
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    assert {c["condition"]: c["shaping"] for c in progress["conditions"]} == {"Q-OBS-P": "cost", "P": "paper"}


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
