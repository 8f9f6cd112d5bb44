"""Per-condition shaping in learning studies, over HTTP: the server's learners are the batched ones."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from legibility.engines import SessionSpec, train_sessions
from legibility.environment import PRESETS
from legibility.frontier import standing
from legibility.learner import StepLearner
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from server.models import Condition, Run
from server.runs.worker import run_once
from tests.factories import ADMIN, create, learning_config

CONDITIONS = [
    {"observer": "Q-OBS-P", "runs": 2},
    {"name": "P cost", "observer": "Q-OBS-P", "runs": 2, "shaping": "cost"},
    {"name": "D potential", "observer": "Q-OBS-D", "runs": 2, "shaping": "potential"},
    {"name": "L cost", "observer": "Q-OBS-L", "runs": 1, "shaping": "cost"},
]


def test_each_condition_learns_with_its_own_shaping_bit_for_bit(app_client):
    create(app_client, learning_config(episodes=6, conditions=CONDITIONS))
    db = app_client.app.state.db
    while run_once(db):
        pass
    with db.transaction() as session:
        runs = [
            (condition.name, condition.observer, run.index, StepLearner.from_json(run.state))
            for run, condition in session.execute(
                select(Run, Condition).join(Condition, Condition.id == Run.condition_id).order_by(Run.id)
            )
        ]
    assert len(runs) == 7
    shaping_of = {"Q-OBS-P": "policy", "P cost": "cost", "D potential": "potential", "L cost": "cost"}
    for name, observer, index, learner in runs:
        assert learner.done and learner.params.shaping == shaping_of[name]
        params = LearningParameters(shaping=shaping_of[name])
        spec = SessionSpec(
            PRESETS["env1"], make_observer(observer), seed=1, run=index, episodes=6, params=params
        )
        assert np.array_equal(train_sessions([spec]).q[0], learner.q), name
    progress = app_client.get("/api/v1/admin/studies/study", headers=ADMIN).json()
    for run in progress["runs"]:
        detail = app_client.get(f"/api/v1/admin/studies/study/runs/{run['run']}", headers=ADMIN).json()
        expected = standing(PRESETS["env1"], detail["greedy_trajectory"])
        assert run["final_length"] == expected["length"] == len(detail["greedy_trajectory"]) - 1
        assert run["final_frontier_gap"] == expected["frontier_gap"]
        assert (run["final_frontier_gap"] is None) == (not run["final_reached"])
        if run["final_reached"]:
            assert run["final_frontier_gap"] >= -1e-12


@pytest.mark.parametrize(
    ("conditions", "parameters", "message"),
    [
        ([{"observer": "Q-OBS-L", "shaping": "potential"}], {}, "conditions[0].shaping: 'potential' needs"),
        ([{"observer": "Q-L"}, {"observer": "human", "shaping": "potential"}], {}, "conditions[1].shaping"),
        # set for the whole study: the field named is the one the user set
        ([{"observer": "Q-OBS-L"}], {"shaping": "potential"},
         "parameters.shaping: 'potential' needs an observer whose O-hat is a function of the cell; "
         "conditions[0] (Q-OBS-L)'s depends on the whole prefix"),
        ([{"observer": "Q-OBS-P", "shaping": "bonus"}], {}, "conditions[0].shaping: Input should be"),
    ],
)
def test_a_shaping_a_condition_cannot_take_is_refused_by_name(app_client, conditions, parameters, message):
    config = learning_config(conditions=conditions, parameters=parameters)
    response = app_client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert response.status_code == 422, response.text
    assert response.json()["error"] and message in response.json()["message"]
    assert app_client.get("/api/v1/admin/studies", headers=ADMIN).json() == []
