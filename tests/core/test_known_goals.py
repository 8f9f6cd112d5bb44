"""Observers who know only some goals: scoring, the simulated observers' tables, training and
``legibility robustness``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from legibility.environment import PRESETS, Environment
from legibility.experiment import ExperimentConfig
from legibility.inference import known_environment, legibility, target_probability_table
from legibility.learner import cell_tables
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from legibility.robustness import partial_observers

#: 3 x 3, start at the bottom middle, the target top left, goal 1 top right, goal 2 bottom right.
TINY = Environment(name="tiny", rows=3, cols=3, start=(2, 1), goals=((0, 0), (0, 2), (2, 2)), target=0,
                   prior=(1.0, 3.0, 2.0))  # fmt: skip
PATH = [[2, 1], [1, 1], [1, 0], [0, 0]]


def test_scoring_for_an_observer_who_knows_goals_0_and_1_by_hand(cli):
    """Known {0, 1}: the prior [1, 3] renormalised is [1/4, 3/4]; d(s0, g) = 3 for both. At the start
    and at [1, 1] (two steps from both) P(g*) = 1/4; at [1, 0] and [0, 0] the target is two steps
    nearer than goal 1 (relative to s0): x = e^2 / (e^2 + 3). lambda = (3/4 + 2/4 + x) / 6."""
    x = math.e**2 / (math.e**2 + 3)
    expected = (0.75 + 0.5 + x) / 6
    assert legibility(TINY, [tuple(c) for c in PATH], known_goals=(0, 1)) == pytest.approx(expected, abs=1e-12)
    result = json.loads(cli("score", "--env-file", _tiny_file(cli), "--path", json.dumps(PATH), "--known-goals", "1,0",
                            "--json").stdout)  # fmt: skip
    assert result["known_goals"] == [0, 1]
    assert result["legibility"] == pytest.approx(expected, abs=1e-12)
    assert result["target_probability"] == pytest.approx([0.25, 0.25, x, x], abs=1e-12)
    assert [row[2] for row in result["goal_probabilities"]] == [0.0] * 4  # goal 2 is unknown to it
    assert [row[0] + row[1] for row in result["goal_probabilities"]] == pytest.approx([1.0] * 4)
    every = json.loads(cli("score", "--env-file", _tiny_file(cli), "--path", json.dumps(PATH), "--json").stdout)
    all_known = json.loads(cli("score", "--env-file", _tiny_file(cli), "--path", json.dumps(PATH), "--known-goals",
                               "0,1,2", "--json").stdout)  # fmt: skip
    assert {k: v for k, v in all_known.items() if k != "known_goals"} == every
    # the target alone: P(g*) = 1 everywhere, lambda 1
    alone = json.loads(cli("score", "--env-file", _tiny_file(cli), "--path", json.dumps(PATH), "--known-goals", "0",
                           "--json").stdout)  # fmt: skip
    assert alone["legibility"] == 1.0


_FILES: dict[str, str] = {}


def _tiny_file(cli) -> str:
    import tempfile

    if "tiny" not in _FILES:
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(TINY.to_dict(), f)
        _FILES["tiny"] = f.name
    return _FILES["tiny"]


@pytest.mark.parametrize(
    ("known", "message"),
    [("1,2", "--known-goals: must include the target, goal 0 of env4"),
     ("0,3", "--known-goals: 3 is not a goal index of env4 (0..2)"),
     ("0,x", "--known-goals: expected goal indices")],
)  # fmt: skip
def test_score_and_simulate_refuse_a_set_without_the_target_or_out_of_range(cli, known, message):
    path = json.dumps([[8, 4], [7, 4]])
    for args in (["score", "--env", "env4", "--path", path], ["simulate", "--env", "env4", "--sessions", "1",
                                                               "--episodes", "1"]):  # fmt: skip
        refused = cli(*args, "--known-goals", known, check=False)
        assert refused.returncode == 2
        assert message in refused.stderr and len(refused.stderr.strip().splitlines()) == 1


def test_the_simulated_observers_use_the_known_goals_alone():
    env = PRESETS["env2"]  # target [2, 7], goals [2, 1] and [0, 4]
    tables = cell_tables(env)
    here = env.index((5, 4))
    d = env.goal_distances[here].astype(float)
    q_obs_d = make_observer("Q-OBS-D", known_goals=(0, 2)).cell_table(tables)
    assert q_obs_d[here] == pytest.approx(math.exp(-0.3 * d[0]) / (math.exp(-0.3 * d[0]) + math.exp(-0.3 * d[2])))
    q_obs_p = make_observer("Q-OBS-P", known_goals=(0, 2)).cell_table(tables)
    d0 = env.goal_distances[env.start_index].astype(float)
    a0, a2 = d0[0] - d[0], d0[2] - d[2]
    assert q_obs_p[here] == pytest.approx(math.exp(a0) / (math.exp(a0) + math.exp(a2)))
    assert np.array_equal(q_obs_p, target_probability_table(env, (0, 2)))
    assert make_observer("Q-OBS-L", known_goals=(0, 2)).belief_table(tables) is q_obs_p
    # every goal known is the paper's observer, bit for bit
    assert np.array_equal(make_observer("Q-OBS-P", known_goals=(0, 1, 2)).cell_table(tables), tables.p_target)
    assert known_environment(env, None) is env and known_environment(env, (2, 1, 0)) is env


def test_training_with_a_partial_observer_is_a_condition_setting():
    params = LearningParameters(observer_known_goals=[2, 0])
    assert params.observer_known_goals == (0, 2)
    assert params.to_dict()["observer_known_goals"] == [0, 2]
    assert LearningParameters.from_dict(params.to_dict()) == params
    assert "observer_known_goals" not in LearningParameters().to_dict()  # stored configs read as before
    with pytest.raises(ValueError, match="observer_known_goals: must include the target"):
        ExperimentConfig(env="env4", observer_known_goals=(1, 2))
    with pytest.raises(ValueError, match="observer_known_goals"):
        LearningParameters(observer_known_goals=[])


def test_simulate_with_known_goals(cli):
    args = ["simulate", "--env", "env2", "--algorithm", "Q-OBS-P", "Q-OBS-L", "--sessions", "4", "--episodes", "20",
            "--json"]  # fmt: skip
    partial = json.loads(cli(*args, "--known-goals", "0,2").stdout)["results"]
    full = json.loads(cli(*args).stdout)["results"]
    every = json.loads(cli(*args, "--known-goals", "0,1,2").stdout)["results"]
    assert every == full
    assert [r["mean_legibility"] for r in partial] != [r["mean_legibility"] for r in full]


def test_robustness_on_env4(cli, tmp_path):
    env = PRESETS["env4"]
    assert partial_observers(env) == [(0,), (0, 1), (0, 2), (0, 1, 2)]
    figure = tmp_path / "robustness.png"
    report = json.loads(cli("robustness", "--env", "env4", "--sessions", "8", "--episodes", "60", "--json",
                            "--figure", str(figure)).stdout)  # fmt: skip
    assert report["env"] == "env4"
    assert report["observers"] == [[0], [0, 1], [0, 2], [0, 1, 2]]
    assert len(report["observers"]) == 2 ** (env.n_goals - 1)
    names = [s["strategy"] for s in report["strategies"]]
    assert names == ["Q-L", "Q-OBS-D", "Q-OBS-P", "Q-OBS-L", "frontier"]
    # no --shaping: each algorithm its own default form, named with it (the frontier learns nothing)
    assert [s["shaping"] for s in report["strategies"]] == ["paper", "policy", "policy", "policy", None]
    for s in report["strategies"]:
        assert len(s["by_observer"]) == 4
        assert s["worst"] <= s["mean"] + 1e-12
        assert s["worst"] == min(s["by_observer"])
        assert s["by_observer"][0] == 1.0  # the target alone: every prefix names it
    # the full-knowledge observer is the paper's: the frontier's lambda is `score`'s
    frontier = report["strategies"][-1]
    best = json.loads(cli("frontier", "--env", "env4", "--extra", "0", "--json").stdout)["frontier"][0]
    scored = json.loads(cli("score", "--env", "env4", "--path", json.dumps(best["path"]), "--json").stdout)
    assert frontier["by_observer"][-1] == scored["legibility"]
    # and each strategy's full-knowledge mean is simulate's mean lambda of the same sessions
    results = json.loads(cli("simulate", "--env", "env4", "--sessions", "8", "--episodes", "60", "--json").stdout)
    for s, r in zip(report["strategies"][:4], results["results"], strict=True):
        assert s["strategy"] == r["algorithm"] and s["trajectories"] == r["successes"]
        assert s["by_observer"][-1] == pytest.approx(r["mean_legibility"], abs=1e-12)
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_robustness_of_learners_trained_by_observers_who_know_only_some_goals(cli):
    report = json.loads(cli("robustness", "--env", "env4", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "6",
                            "--episodes", "60", "--train-known-goals", "0,1", "--json").stdout)  # fmt: skip
    names = [s["strategy"] for s in report["strategies"]]
    assert names == ["Q-L", "Q-OBS-P", "Q-OBS-P knows 0,1", "frontier"]  # Q-L has no observer to restrict
    trained = report["strategies"][2]
    # the same sessions as simulate's with that observer; their lambda to the full-knowledge observer
    results = json.loads(cli("simulate", "--env", "env4", "--algorithm", "Q-OBS-P", "--sessions", "6", "--episodes",
                             "60", "--known-goals", "0,1", "--json").stdout)["results"][0]  # fmt: skip
    assert trained["trajectories"] == results["successes"]
    assert trained["by_observer"][-1] == pytest.approx(results["mean_legibility"], abs=1e-12)
    refused = cli("robustness", "--env", "env4", "--train-known-goals", "1,2", "--json", check=False)
    assert refused.returncode != 0 and "--train-known-goals" in refused.stderr
