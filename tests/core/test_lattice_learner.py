"""The step-by-step learner (the server's runs) on a plane's lattice: 8 actions, and Q-OBS-L by the
plane's continuous model, bit for bit with the numpy engine through JSON round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

from legibility.engines import SessionSpec, train_sessions
from legibility.lattice import lattice_of
from legibility.learner import StepLearner
from legibility.observers import make_observer
from legibility.parameters import LearningParameters, Shaping
from legibility.plane import Plane

PLANE = {"kind": "plane", "name": "obstacles", "width": 8, "height": 8, "start": [4, 0.5],
         "goals": [[2, 6.5], [6, 6.5]], "obstacles": [[[3, 3], [5, 3], [5, 4], [3, 4]]]}  # fmt: skip


def lattice():  # type: ignore[no-untyped-def]
    return lattice_of(Plane.from_dict(PLANE), 1.0)


@pytest.mark.parametrize(("observer", "shaping"), [
    ("Q-L", "paper"), ("Q-OBS-D", "cost"), ("Q-OBS-P", "potential"), ("Q-OBS-P", "paper"), ("Q-OBS-L", "paper"),
    ("Q-OBS-L", "cost"), ("Q-OBS-L", "policy"), ("Q-OBS-D", "policy"), ("Q-OBS-P", "policy"),
])  # fmt: skip
def test_a_run_on_a_lattice_is_the_numpy_engines_bit_for_bit_through_round_trips(observer, shaping):
    env = lattice()
    params = LearningParameters(shaping=Shaping(shaping), max_steps=80)
    model = make_observer(observer, sigma=params.sigma)
    batch = train_sessions([SessionSpec(env, model, seed=5, run=r, episodes=60, params=params) for r in range(2)],
                           engine="numpy")  # fmt: skip
    rng = np.random.default_rng(0)
    for run in range(2):
        learner = StepLearner(env, seed=5, run=run, episodes=60, params=params)
        assert learner.q.shape == (env.n_cells, 8)
        while not learner.done:
            learner.advance_with_model(model, max_steps=int(rng.integers(1, 90)))
            learner = StepLearner.from_json(learner.to_json())  # the server stores every chunk
        assert learner.q.tobytes() == batch.q[run].tobytes()
        assert learner.steps_trained == batch.steps_trained[run]
        greedy = learner.greedy()
        assert [env.index(c) for c in greedy.cells] == batch.greedy[run].tolist()


def test_a_lattice_batch_of_several_forms_is_each_learners_own_bit_for_bit():
    # simulate's default on a plane: Q-L paper beside policy-shaped observers, in one batch
    env = lattice()
    sessions = [("Q-L", Shaping.PAPER), ("Q-OBS-D", Shaping.POLICY), ("Q-OBS-L", Shaping.COST),
                ("Q-OBS-P", Shaping.POLICY)]  # fmt: skip
    specs = [SessionSpec(env, make_observer(name), seed=7, run=r, episodes=40,
                         params=LearningParameters(shaping=form, max_steps=80)) for r, (name, form) in enumerate(sessions)]  # fmt: skip
    batch = train_sessions(specs, engine="numpy")
    for r, spec in enumerate(specs):
        learner = StepLearner(env, seed=7, run=r, episodes=40, params=spec.params)
        while not learner.done:
            learner.advance_with_model(spec.observer, max_steps=200)
        assert learner.q.tobytes() == batch.q[r].tobytes()
        assert [env.index(c) for c in learner.greedy().cells] == batch.greedy[r].tolist()


def test_a_restored_learner_names_its_lattice_and_gets_the_same_instance():
    env = lattice()
    learner = StepLearner(env, seed=1, run=0, episodes=3)
    state = json.loads(learner.to_json())
    assert state["env"]["kind"] == "plane" and state["env"]["resolution"] == 1.0
    restored = StepLearner.from_json(learner.to_json())
    assert restored.env == env and restored.env.n_actions == 8
    assert StepLearner.from_json(learner.to_json()).env is restored.env  # cached: its tables are built once


def test_q_obs_l_on_a_lattice_is_the_planes_legibility_of_the_prefix_polyline():
    env = lattice()
    learner = StepLearner(env, seed=2, run=0, episodes=1, params=LearningParameters(max_steps=50))
    model = make_observer("Q-OBS-L")
    for _ in range(6):
        snippet = learner.propose()
        assert snippet is not None
        o_hat = learner.model_feedback(model)
        assert o_hat == pytest.approx(env.path_legibility(list(snippet.indices)), abs=1e-12)
        learner = StepLearner.from_json(learner.to_json())  # replayed sums are the running ones
        assert learner.model_feedback(model) == o_hat
        learner.feedback(o_hat)


def test_a_policy_shaped_learner_on_a_lattice_keeps_8_label_balances_a_cell_as_the_numpy_engine():
    env = lattice()
    params = LearningParameters(shaping=Shaping.POLICY, max_steps=80)
    model = make_observer("Q-OBS-L")
    batch = train_sessions([SessionSpec(env, model, seed=3, run=0, episodes=30, params=params)], engine="numpy")
    learner = StepLearner(env, seed=3, run=0, episodes=30, params=params)
    while not learner.done:
        learner.advance_with_model(model, max_steps=37)
    state = json.loads(learner.to_json())
    assert batch.delta is not None and batch.delta[0] is not None
    assert batch.delta[0].shape == (env.n_cells, 8)
    assert state["delta"] == batch.delta[0].reshape(-1).tolist()
    assert any(state["delta"][a::8] != [0] * env.n_cells for a in range(4, 8))  # the diagonal moves are labelled
    state["delta"] = state["delta"][: 4 * env.n_cells]  # a grid's 4 a cell: refused by name
    with pytest.raises(ValueError, match=f"delta: {4 * env.n_cells} entries, expected {8 * env.n_cells}"):
        StepLearner.from_state(state)
